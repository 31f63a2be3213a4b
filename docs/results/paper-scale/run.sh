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
set -euo pipefail
CONFIG=${CONFIG:-configs/paper-scale.toml}
SIM_CONFIG=${SIM_CONFIG:-configs/calibrated/mujoco.toml}  # the fast path's simulator options
RUN=${RUN:-runs/paper-scale}
EPISODES=${EPISODES:-36000}        # 30,000 train + 3,000 val + 3,000 test
DRAKE_FIRST=${DRAKE_FIRST:-36000}  # beyond every index of the fast-path data
DRAKE_EPISODES=${DRAKE_EPISODES:-600}
WORKERS=${WORKERS:-$(nproc)}
EPOCHS=${EPOCHS:-50}
TRIALS=${TRIALS:-10}
DEVICE=${DEVICE:-auto}
mkdir -p "$RUN"
TIMES="$RUN/times.jsonl"

stage() {  # name, command...: run it and append its wall time to times.jsonl; with DONE=FILE
  local name=$1 t0  # set, skipped when FILE is newer than the checkpoint
  shift
  if [ -n "${DONE:-}" ] && [ "$DONE" -nt "$RUN/train/best.pt" ]; then
    echo "== $name: done ($DONE is newer than the checkpoint)"
    return
  fi
  t0=$(date +%s.%N)
  echo "== $name: $*"
  "$@"
  python3 -c "import json,sys; print(json.dumps({'stage': sys.argv[1], 'seconds': round(float(sys.argv[3]) - float(sys.argv[2]), 1)}))" \
    "$name" "$t0" "$(date +%s.%N)" >> "$TIMES"
}

stage data drc generate --config "$SIM_CONFIG" --episodes "$EPISODES" --workers "$WORKERS" \
  --out "$RUN/data/fast" --set generate.episodes_per_shard=250
stage drake_test drc generate --config configs/drake.toml --first-episode "$DRAKE_FIRST" \
  --episodes "$DRAKE_EPISODES" --workers "$WORKERS" --out "$RUN/data/drake-test"
TRAIN=(drc train --config "$CONFIG" --dataset "$RUN/data/fast" --out "$RUN/train" \
  --epochs "$EPOCHS" --device "$DEVICE")
if [ -f "$RUN/train/last.pt" ]; then TRAIN+=(--resume "$RUN/train/last.pt"); fi
stage train "${TRAIN[@]}"
DONE=$RUN/eval/same/eval.json stage eval_same drc evaluate --config "$CONFIG" --checkpoint "$RUN/train/best.pt" \
  --out "$RUN/eval/same" --split test --device "$DEVICE"
DONE=$RUN/eval/drake/eval.json stage eval_drake drc evaluate --config "$CONFIG" --checkpoint "$RUN/train/best.pt" \
  --dataset "$RUN/data/drake-test" --out "$RUN/eval/drake" --split all --device "$DEVICE"
DONE=$RUN/track/track.json stage track drc track --config "$CONFIG" --backend drake --checkpoint "$RUN/train/best.pt" \
  --trials "$TRIALS" --out "$RUN/track"
python3 -m drc.paper_summary "$RUN"
