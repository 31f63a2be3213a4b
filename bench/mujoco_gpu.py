"""MuJoCo C against MuJoCo Warp: label agreement on identical episodes, and MuJoCo Warp's
throughput at several world counts with its time split.

- agreement: the same `--episodes` specs through the shared driver on MuJoCo C (threads of
  one process) and MuJoCo Warp (`--device`), per-metric differences with
  `crossval.agreement.episode_differences` / `summarize`. Both use the CG solver (MuJoCo Warp
  refuses Newton for a flex under the discrete integrator).
- throughput: per world count B, a warm-up batch of B episodes (compiles and captures; not
  timed), then a timed batch of B other episodes through the shared runner without a camera
  (states, label checks and schema rows; the runner's end-of-episode rule); transitions/s and
  the split build / solver (with device labels) / readback / labels (host assembly).
- batched vs alone (`--check-batch`): 3 episodes batched and each alone on the device, the
  largest label difference, and a diverging world among them (bench/_episodes.py).

    python bench/mujoco_gpu.py --device cpu --episodes 2 --worlds 1,2 --max-steps 4 --tool-cells 2
    python bench/mujoco_gpu.py --device cuda --episodes 20 --worlds 1,64,1024,4096 --check-batch
Writes bench/results/mujoco_gpu.json (its device's section, merged).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._episodes import check_batch as check_batch_of
from bench._episodes import episode_counts
from crossval.agreement import episode_differences, summarize
from sims.backends.base import make_backend
from sims.camera import Camera
from sims.config import load_generation_config
from sims.episode import run_batch
from sims.jsonio import write_json
from sims.scene import sample_episode

OUT = Path(__file__).resolve().parent / "results" / "mujoco_gpu.json"


def _config(args: argparse.Namespace, engine: str, worlds: int):
    over = {
        "sim.mujoco.engine": engine,
        "sim.mujoco.solver": "CG",
        "sim.mujoco.worlds": worlds,
        "tool.cells": args.tool_cells,
        "policy.max_steps": args.max_steps,
    }
    if engine == "warp":
        over["sim.device"] = args.device
    return load_generation_config(None, over)


def agreement(args: argparse.Namespace) -> dict[str, Any]:
    """The same episodes on both engines through the shared driver."""
    steps: dict[str, list[dict[str, np.ndarray] | None]] = {}
    wall: dict[str, float] = {}
    for engine in ("c", "warp"):
        worlds = min(args.episodes, 8) if engine == "c" else args.episodes
        cfg = _config(args, engine, worlds)
        specs = [sample_episode(cfg, i) for i in range(args.episodes)]
        backend = make_backend(cfg)
        t0 = time.perf_counter()
        try:
            out = []
            for k in range(0, len(specs), worlds):
                out += run_batch(backend, specs[k : k + worlds], Camera(cfg.camera), cfg)
        finally:
            backend.close()
        wall[engine] = time.perf_counter() - t0
        steps[engine] = [r.steps if r.status == "ok" else None for r in out]
    pairs = [
        episode_differences(a, b)
        for a, b in zip(steps["c"], steps["warp"], strict=True)
        if a is not None and b is not None
    ]
    return {
        "episodes": args.episodes,
        "kept_by_both": len(pairs),
        "rejected": {e: sum(s is None for s in v) for e, v in steps.items()},
        "wall_s_including_compile": wall,
        "differences": summarize(pairs),
    }


def _run_backend(backend, specs) -> int:
    """Transitions of `specs` through the shared runner without a camera."""
    results = run_batch(backend, specs, None, backend.cfg)
    return episode_counts(results)["transitions"]


def check_batch(args: argparse.Namespace) -> dict[str, Any]:
    """The same 3 episodes batched and alone on MuJoCo Warp (`--device`)."""
    return check_batch_of(_config(args, "warp", 3))


def throughput(args: argparse.Namespace, worlds: int) -> dict[str, Any]:
    cfg = _config(args, "warp", worlds)
    backend = make_backend(cfg)
    try:
        t0 = time.perf_counter()
        _run_backend(backend, [sample_episode(cfg, i) for i in range(worlds)])  # warm-up
        warm = time.perf_counter() - t0
        specs = [sample_episode(cfg, worlds + i) for i in range(worlds)]
        t0 = time.perf_counter()
        transitions = _run_backend(backend, specs)
        wall = time.perf_counter() - t0
        split = backend.timings()
    finally:
        backend.close()
    return {
        "worlds": worlds,
        "warm_up_s": warm,
        "wall_s": wall,
        "transitions": transitions,
        "transitions_per_s": transitions / wall,
        "split_s": {k: split.get(k) for k in ("build", "settle", "solver", "readback", "labels")},
        "substeps": split.get("substeps"),
        "capped_substeps": split.get("capped_substeps"),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda", help="Warp device of MuJoCo Warp (cpu, cuda[:k])")
    p.add_argument("--episodes", type=int, default=20, help="episodes compared on both engines")
    p.add_argument("--worlds", default="1,64,1024,4096", help="world counts for throughput")
    p.add_argument("--max-steps", type=int, default=40)
    p.add_argument("--tool-cells", type=int, default=3)
    p.add_argument("--check-batch", action="store_true", help="batched vs alone on the device")
    p.add_argument("--out", type=Path, default=OUT)
    args = p.parse_args(argv)
    import mujoco_warp
    import warp as wp

    section: dict[str, Any] = {
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "host": platform.node(),
        "versions": {"mujoco-warp": mujoco_warp.__version__, "warp-lang": wp.__version__},
    }
    section["agreement"] = agreement(args)
    print(json.dumps(section["agreement"]["differences"], indent=1, default=float), flush=True)
    section["throughput"] = []
    for b in (int(x) for x in args.worlds.split(",")):
        row = throughput(args, b)
        print(json.dumps(row, default=float), flush=True)
        section["throughput"].append(row)
        _save(args, section)  # partial results survive a later failure or time-out
    if args.check_batch:
        section["batch_check"] = check_batch(args)
        print(json.dumps(section["batch_check"], default=float), flush=True)
    _save(args, section)
    print(f"wrote {args.out}")
    return 0


def _save(args: argparse.Namespace, section: dict[str, Any]) -> None:
    """Merge this device's section into the result file."""
    merged = json.loads(args.out.read_text()) if args.out.exists() else {}
    merged[args.device.split(":")[0]] = section
    write_json(args.out, merged)


if __name__ == "__main__":
    sys.exit(main())
