#!/usr/bin/env bash
# Paper losses vs paper losses + the env-force loss through the CQP (train.env_cqp_weight),
# each model trained on one training set and evaluated on Drake's 600-episode test set
# (docs/results/drake-test-600) and on its own test split; then summary.json / summary.md.
# Every stage resumes or is skipped when done (training from last.pt; an evaluation newer
# than its checkpoint is kept): run it again with the same variables to continue.
#
#   bash docs/results/env-cqp/run.sh
#   SETS="mujoco_calibrated=runs/cqp/data/mujoco_calibrated" \
#       VARIANTS="paper cqp-w0.3:train.env_cqp_weight=0.3" bash docs/results/env-cqp/run.sh
#
# SETS: name=dataset pairs (the 2,000-episode training sets); VARIANTS: name[:FIELD=VALUE,...]
# (--set overrides of configs/env-cqp.toml); DRC, PYTHON: how drc and python are started.
set -euo pipefail
CONFIG=${CONFIG:-configs/env-cqp.toml}
RUN=${RUN:-runs/env-cqp}
DRAKE_TEST=${DRAKE_TEST:-runs/paper-scale/data/drake-test}
SETS=${SETS:-"mujoco_calibrated=$RUN/data/mujoco_calibrated drake=$RUN/data/drake"}
VARIANTS=${VARIANTS:-"paper cqp-w1:train.env_cqp_weight=1.0"}
read -r -a DRC <<< "${DRC:-drc}"
read -r -a PY <<< "${PYTHON:-python3}"
mkdir -p "$RUN"
TIMES="$RUN/times.jsonl"

timed() {  # name, command...: run it; append wall and CPU seconds and exit status to times.jsonl
  local name=$1 rc=0
  shift
  echo "== $name: $*"
  /usr/bin/time -f '%e %U %S' -o "$RUN/.time.$$" "$@" || rc=$?
  read -r wall user sys < <(tail -n 1 "$RUN/.time.$$")
  python3 -c "import json,sys; print(json.dumps({'stage': sys.argv[1], 'wall_s': float(sys.argv[2]), 'cpu_s': round(float(sys.argv[3]) + float(sys.argv[4]), 2), 'exit': int(sys.argv[5]), 'host': sys.argv[6]}))" \
    "$name" "$wall" "$user" "$sys" "$rc" "$(hostname)" >> "$TIMES"
  return "$rc"
}

for set in $SETS; do
  name=${set%%=*} data=${set#*=}
  if [ ! -f "$data/meta/info.json" ]; then
    echo "== $name: $data has no meta/info.json: not run"
    continue
  fi
  for variant in $VARIANTS; do
    vname=${variant%%:*} sets=()
    if [[ $variant == *:* ]]; then
      IFS=, read -r -a fields <<< "${variant#*:}"
      for f in "${fields[@]}"; do sets+=(--set "$f"); done
    fi
    out=$RUN/models/$name/$vname
    train=("${DRC[@]}" train --config "$CONFIG" --dataset "$data" --out "$out" "${sets[@]}")
    if [ -f "$out/last.pt" ] && [ ! -f "$out/.done" ]; then train+=(--resume "$out/last.pt"); fi
    if [ ! -f "$out/.done" ]; then timed "train $name/$vname" "${train[@]}" && touch "$out/.done"; fi
    for test in drake same; do
      ev=$out/eval-$test
      if [ -f "$ev/eval.json" ] && [ "$ev/eval.json" -nt "$out/best.pt" ]; then continue; fi
      if [ $test = drake ]; then
        [ -f "$DRAKE_TEST/meta/info.json" ] || { echo "== $DRAKE_TEST not ready"; continue; }
        where=(--dataset "$DRAKE_TEST" --split all)
      else
        where=(--split test)
      fi
      timed "evaluate $name/$vname on $test" "${DRC[@]}" evaluate --config "$CONFIG" \
        --checkpoint "$out/best.pt" "${where[@]}" --out "$ev"
    done
  done
done
"${PY[@]}" docs/results/env-cqp/summarize.py "$RUN" --out "${SUMMARY_OUT:-$RUN}"
