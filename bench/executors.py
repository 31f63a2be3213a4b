"""The same MuJoCo generation job with one worker, the local process pool and Ray.

    python bench/executors.py --episodes 24 --workers 2

Each case generates the identical dataset (same seeds) into a fresh directory; reports wall
time and transitions per second, and checks the datasets are equal.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np


def run_case(executor: str, workers: int, episodes: int, root: Path) -> dict:
    from sims.config import GenerationConfig
    from sims.generate import generate

    cfg = GenerationConfig(
        sim={"backend": "mujoco"},
        generate={
            "episodes": episodes,
            "workers": workers,
            "executor": executor,
            "episodes_per_shard": 4,
            "out": str(root),
        },
    )
    t0 = time.perf_counter()
    info = generate(cfg, progress=False)
    wall = time.perf_counter() - t0
    transitions = info["counts"]["steps"] - info["counts"]["ok"]
    return {
        "executor": executor,
        "workers": workers,
        "episodes": episodes,
        "wall_s": wall,
        "transitions": transitions,
        "transitions_per_s": transitions / wall,
        "loadavg_after": os.getloadavg(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=24)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="bench/results/executors.json")
    args = ap.parse_args()
    from sims.store import Dataset

    cases, dirs = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for executor, workers in (("local", 1), ("local", args.workers), ("ray", args.workers)):
            root = Path(tmp) / f"{executor}{workers}"
            cases.append(run_case(executor, workers, args.episodes, root))
            dirs.append(root)
            print(json.dumps(cases[-1]), flush=True)
        ref = [e.steps["block_pose"] for e in Dataset(dirs[0]).episodes(("block_pose",))]
        identical = all(
            all(
                np.array_equal(a, b)
                for a, b in zip(
                    ref,
                    [e.steps["block_pose"] for e in Dataset(d).episodes(("block_pose",))],
                    strict=True,
                )
            )
            for d in dirs[1:]
        )
    result = {
        "benchmark": "executors",
        "machine": {
            "cpus": os.cpu_count(),
            "processor": platform.processor() or platform.machine(),
            "loadavg_start": cases[0]["loadavg_after"],
        },
        "cases": cases,
        "identical_datasets": identical,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(f"identical datasets: {identical}; wrote {args.out}")


if __name__ == "__main__":
    main()
