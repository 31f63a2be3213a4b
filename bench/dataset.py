"""A whole dataset build, end to end, as a user runs it: `drc generate` in a child process
(its workers included), then `drc inspect`; wall time, CPU time of the whole process tree,
bytes on disk, episode counts and the inspection's verdict, in one JSON.

    python bench/dataset.py --config configs/calibrated/mujoco.toml --episodes 36000 \
        --workers 2 --out runs/dataset/mujoco --result bench/results/dataset_mujoco.json

A dataset that is already (partly) there is resumed by `drc generate`: the figures then
cover this invocation only (`resumed` says how many shards were kept).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._machine import machine  # noqa: E402


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--config", required=True)
    ap.add_argument("--episodes", type=int, required=True)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--out", required=True, help="dataset directory")
    ap.add_argument("--result", required=True, help="JSON written here")
    ap.add_argument("--set", action="append", default=[], help="extra drc generate overrides")
    args = ap.parse_args()

    drc = [sys.executable, "-m", "drc"]
    out = Path(args.out)
    before = len(list((out / "data").glob("shard-*.h5"))) if out.exists() else 0
    cmd = [*drc, "generate", "--config", args.config, "--episodes", str(args.episodes)]
    cmd += ["--workers", str(args.workers), "--out", str(out)]
    for s in args.set:
        cmd += ["--set", s]
    info = machine(["mujoco", "drake", "newton", "numpy", "h5py"])
    cpu0, wall0 = _children_cpu(), time.perf_counter()
    gen = subprocess.run(cmd, check=False)
    wall, cpu = time.perf_counter() - wall0, _children_cpu() - cpu0
    if gen.returncode:
        sys.exit(f"bench/dataset.py: drc generate exited {gen.returncode}")
    t0 = time.perf_counter()
    ins = subprocess.run(
        [*drc, "inspect", str(out), "--json"], capture_output=True, text=True, check=False
    )
    inspect_s = time.perf_counter() - t0
    report = json.loads(ins.stdout) if ins.returncode == 0 else {"error": ins.stderr[-2000:]}
    manifest = json.loads((out / "meta" / "info.json").read_text())
    counts = manifest["counts"]
    result = {
        "benchmark": "dataset",
        "machine": info,
        "command": " ".join(cmd),
        "config": args.config,
        "episodes": args.episodes,
        "workers": args.workers,
        "resumed_shards": before,
        "wall_s": wall,
        "cpu_s": cpu,
        "cpu_s_per_episode": cpu / max(args.episodes, 1),
        "bytes": _bytes(out),
        "counts": counts,
        "backend_settings": manifest.get("backend_settings"),
        "config_digest": manifest.get("config_digest"),
        "inspect_exit": ins.returncode,
        "inspect_s": inspect_s,
        "inspect": report,
    }
    path = Path(args.result)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=1))
    tmp.replace(path)
    print(
        f"{counts}: {wall / 60:.1f} min wall, {cpu / 60:.1f} CPU-min, "
        f"{result['bytes'] / 2**20:.0f} MiB; inspect exit {ins.returncode}; wrote {path}"
    )


if __name__ == "__main__":
    main()
