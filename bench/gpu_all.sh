#!/usr/bin/env bash
# Every GPU figure on a bare device machine (bench/README.md, "GPU runs"): the folders named
# (default: the one this script is in) were carried by this call; their files join the
# earlier calls' in a stash that lasts while the machine stays warm, the project and every
# archive whose parts are all there are unpacked, and bench/gpu_all.py runs what it can.
# What follows "--" goes to bench/gpu_all.py.
#
#   bash .carry/a/gpu_all.sh .carry/a .carry/state   # call 1: project, small wheels, Warp's
#                                                    # part 1, what an earlier machine returned
#   bash .carry/b/gpu_all.sh                         # call 2: Warp's part 2 (and so on)
#   bash .carry/a/gpu_all.sh .carry/a -- --stages training --deadline 300
set -uo pipefail
export DRC_GPU_T0=${DRC_GPU_T0:-$(date +%s)}  # the driver's deadline counts from here
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
STASH=${DRC_GPU_STASH:-/tmp/drc-gpu}
export DRC_GPU_STASH="$STASH"  # the calibrate stage finds the carried labels there
dirs=()
while [ $# -gt 0 ] && [ "$1" != "--" ]; do dirs+=("$1"); shift; done
[ $# -gt 0 ] && shift  # the "--"
[ ${#dirs[@]} -gt 0 ] || dirs=("$HERE")
mkdir -p "$STASH/parts" "$STASH/drc"
for d in "${dirs[@]}"; do
  for f in "$d"/*; do
    if [ -f "$f" ]; then cp -f "$f" "$STASH/parts/"; fi
  done
done
if [ ! -f "$STASH/parts/drc.tar.gz" ]; then
  echo "gpu_all.sh: no drc.tar.gz carried (bench/gpu_carry.py prepare makes it)" >&2
  exit 2
fi
tar -xzf "$STASH/parts/drc.tar.gz" -C "$STASH/drc" || exit 2
cd "$STASH/drc" || exit 2
PY=${PYTHON:-python3}
"$PY" bench/gpu_all.py --install "$STASH" || exit 2
export PYTHONPATH="$STASH/site:$STASH/drc${PYTHONPATH:+:$PYTHONPATH}"
export WARP_CACHE_PATH=${WARP_CACHE_PATH:-$STASH/warp-cache}
export PYTHONUNBUFFERED=1
exec "$PY" bench/gpu_all.py --out "${OUT:-$STASH/out}" "$@"
