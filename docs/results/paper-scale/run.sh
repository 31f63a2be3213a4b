#!/usr/bin/env bash
# The paper-scale run, every stage (configs/paper-scale.toml): data on the fast path, the
# Drake test set, training, evaluation on both test sets, force tracking on Drake, and
# summary.json (counts next to the paper's, per-stage times summed over the invocations).
# Each stage resumes where an interrupted one stopped (generation by shards, training from
# last.pt; an evaluation or tracking report newer than the checkpoint is kept): run it again
# with the same variables to continue.
#
#   bash docs/results/paper-scale/run.sh                     # the paper's sizes
#   EPISODES=240 DRAKE_EPISODES=12 EPOCHS=2 TRIALS=1 RUN=runs/paper-scale-small \
#       bash docs/results/paper-scale/run.sh                 # the same chain, small
#
# STAGES picks the stages this machine runs, so one RUN can be split between a GPU machine
# (STAGES="data train eval_same") and a CPU one holding Drake (STAGES="drake_test eval_drake
# track summary"); DRC is how drc is started (say DRC="python3 -m drc" where the package is on
# PYTHONPATH but not installed). DATA_SET adds options to the data stage, e.g. the data on a
# GPU by the stream executor (bench/gpu_all.py does this):
#   DATA_SET='--set sim.device="cuda" --set generate.executor="stream" --set sim.mujoco.worlds=4096'
set -euo pipefail
CONFIG=${CONFIG:-configs/paper-scale.toml}
SIM_CONFIG=${SIM_CONFIG:-configs/calibrated/mujoco.toml}  # the fast path's simulator options
RUN=${RUN:-runs/paper-scale}
EPISODES=${EPISODES:-36000}        # 30,000 train + 3,000 val + 3,000 test
DRAKE_FIRST=${DRAKE_FIRST:-36000}  # beyond every index of the fast-path data
DRAKE_EPISODES=${DRAKE_EPISODES:-600}
WORKERS=${WORKERS:-$(python3 -c "import os; print(os.cpu_count())")}  # not nproc: it obeys OMP_NUM_THREADS
EPOCHS=${EPOCHS:-50}
TRIALS=${TRIALS:-10}
DEVICE=${DEVICE:-auto}
ALL_STAGES="data drake_test train eval_same eval_drake track summary"
STAGES=" ${STAGES:-$ALL_STAGES} "
for s in $STAGES; do
  if [[ " $ALL_STAGES " != *" $s "* ]]; then
    echo "run.sh: error: STAGES holds '$s'; the stages are: $ALL_STAGES" >&2
    exit 2
  fi
done
read -r -a DRC <<< "${DRC:-drc}"
read -r -a DATA_SET <<< "${DATA_SET:-}"
mkdir -p "$RUN"
TIMES="$RUN/times.jsonl"

stage() {  # name, command...: run it and append its wall time and exit status to times.jsonl
  local name=$1 t0 rc=0  # (a stopped stage's part counts too); with DONE=FILE set, skipped
  shift  # when FILE is newer than the checkpoint; a stage not in STAGES is skipped
  if [[ $STAGES != *" $name "* ]]; then return; fi
  if [ -n "${DONE:-}" ] && [ "$DONE" -nt "$RUN/train/best.pt" ]; then
    echo "== $name: done ($DONE is newer than the checkpoint)"
    return
  fi
  t0=$(date +%s.%N)
  echo "== $name: $*"
  "$@" || rc=$?
  python3 -c "import json,sys; print(json.dumps({'stage': sys.argv[1], 'seconds': round(float(sys.argv[3]) - float(sys.argv[2]), 1), 'exit': int(sys.argv[4]), 'host': sys.argv[5]}))" \
    "$name" "$t0" "$(date +%s.%N)" "$rc" "$(hostname)" >> "$TIMES"
  return "$rc"
}

stage data "${DRC[@]}" generate --config "$SIM_CONFIG" --episodes "$EPISODES" --workers "$WORKERS" \
  --out "$RUN/data/fast" --set generate.episodes_per_shard=250 ${DATA_SET[@]+"${DATA_SET[@]}"}
stage drake_test "${DRC[@]}" generate --config configs/drake.toml --first-episode "$DRAKE_FIRST" \
  --episodes "$DRAKE_EPISODES" --workers "$WORKERS" --out "$RUN/data/drake-test"
TRAIN=("${DRC[@]}" train --config "$CONFIG" --dataset "$RUN/data/fast" --out "$RUN/train" \
  --epochs "$EPOCHS" --device "$DEVICE")
if [ -f "$RUN/train/last.pt" ]; then TRAIN+=(--resume "$RUN/train/last.pt"); fi
stage train "${TRAIN[@]}"
DONE=$RUN/eval/same/eval.json stage eval_same "${DRC[@]}" evaluate --config "$CONFIG" --checkpoint "$RUN/train/best.pt" \
  --out "$RUN/eval/same" --split test --device "$DEVICE"
DONE=$RUN/eval/drake/eval.json stage eval_drake "${DRC[@]}" evaluate --config "$CONFIG" --checkpoint "$RUN/train/best.pt" \
  --dataset "$RUN/data/drake-test" --out "$RUN/eval/drake" --split all --device "$DEVICE"
DONE=$RUN/track/track.json stage track "${DRC[@]}" track --config "$CONFIG" --backend drake --checkpoint "$RUN/train/best.pt" \
  --trials "$TRIALS" --out "$RUN/track"
if [[ $STAGES == *" summary "* ]]; then python3 -m drc.paper_summary "$RUN"; fi
