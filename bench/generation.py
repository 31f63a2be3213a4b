"""Generation throughput per backend, measured side by side in one run.

For each backend (and each Warp world count) a fresh subprocess generates the same episodes
through the real driver (`sims.generate.generate`, one worker: simulation, labels, camera,
writing) and reports wall and CPU time, transitions, simulated time and peak memory.

    python bench/generation.py --backends mujoco,drake,warp --episodes 12
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def measure(backend: str, episodes: int, cells: int, worlds: int, device: str, seed: int) -> dict:
    """Runs inside the subprocess: generate once, return the figures."""
    from sims.config import GenerationConfig
    from sims.generate import generate
    from sims.store import Dataset

    with tempfile.TemporaryDirectory() as tmp:
        cfg = GenerationConfig(
            seed=seed,
            sim={"backend": backend, "device": device, "warp": {"worlds": worlds}},
            tool={"cells": cells},
            generate={
                "episodes": episodes,
                "workers": 1,
                "out": f"{tmp}/data",
                "episodes_per_shard": max(episodes, 1),
            },
        )
        wall0, cpu0 = time.perf_counter(), time.process_time()
        info = generate(cfg, progress=False)
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        ds = Dataset(f"{tmp}/data")
        transitions = in_contact = 0
        for ep in ds.episodes(("tool_in_contact",)):
            touch = ep.steps["tool_in_contact"]
            transitions += len(touch) - 1
            in_contact += int(np.sum(touch[:-1] & touch[1:]))
        sim_time = (
            transitions * cfg.policy.control_period + info["counts"]["ok"] * cfg.policy.settle_time
        )
    return {
        "backend": backend,
        "device": device,
        "worlds": worlds,
        "tool_cells": cells,
        "episodes": episodes,
        "ok": info["counts"]["ok"],
        "rejected": info["counts"]["rejected"],
        "transitions": transitions,
        "in_contact_transitions": in_contact,
        "simulated_s": sim_time,
        "wall_s": wall,
        "cpu_s": cpu,
        "transitions_per_s": transitions / wall,
        "cpu_s_per_simulated_s": cpu / sim_time if sim_time else None,
        "wall_s_per_simulated_s": wall / sim_time if sim_time else None,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "backend_versions": info["backend_versions"],
        "backend_settings": info["backend_settings"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--backends", default="mujoco,drake,warp")
    ap.add_argument("--episodes", type=int, default=12)
    ap.add_argument("--tool-cells", type=int, default=3, help="same tool resolution for all")
    ap.add_argument("--warp-worlds", default="1,16")
    ap.add_argument("--device", default="cpu", help="Warp device")
    ap.add_argument("--repeats", type=int, default=1, help="runs per case; medians reported")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="bench/results/generation.json")
    ap.add_argument("--_child", nargs=5, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._child:
        b, e, c, w, d = args._child
        print(json.dumps(measure(b, int(e), int(c), int(w), d, args.seed)))
        return
    cases = []
    for b in args.backends.split(","):
        worlds = [int(w) for w in args.warp_worlds.split(",")] if b == "warp" else [1]
        for w in worlds:
            episodes = max(args.episodes, w) if b == "warp" else args.episodes
            runs = []
            for _ in range(args.repeats):
                cmd = [
                    sys.executable,
                    __file__,
                    "--seed",
                    str(args.seed),
                    "--_child",
                    b,
                    str(episodes),
                    str(args.tool_cells),
                    str(w),
                    args.device,
                ]
                out = subprocess.run(cmd, capture_output=True, text=True, check=False)
                if out.returncode:
                    runs.append({"backend": b, "worlds": w, "error": out.stderr[-2000:]})
                    break
                runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
            ok = [r for r in runs if "error" not in r]
            case = dict(ok[0]) if ok else runs[-1]
            for key in (
                "wall_s",
                "cpu_s",
                "transitions_per_s",
                "cpu_s_per_simulated_s",
                "wall_s_per_simulated_s",
                "peak_rss_mib",
            ):
                if ok and ok[0].get(key) is not None:
                    case[key] = float(np.median([r[key] for r in ok]))
            case["repeats"] = len(ok)
            cases.append(case)
            print(
                json.dumps(
                    {
                        k: case.get(k)
                        for k in (
                            "backend",
                            "worlds",
                            "transitions_per_s",
                            "cpu_s_per_simulated_s",
                            "peak_rss_mib",
                            "error",
                        )
                    }
                ),
                flush=True,
            )
    by = {(c["backend"], c.get("worlds", 1)): c for c in cases if "error" not in c}
    ratios = {}
    for (b, w), c in by.items():
        if b != "mujoco" and ("mujoco", 1) in by:
            ratios[f"{b}[{w}]/mujoco"] = (
                c["transitions_per_s"] / by[("mujoco", 1)]["transitions_per_s"]
            )
        if b != "drake" and ("drake", 1) in by:
            ratios[f"{b}[{w}]/drake"] = (
                c["transitions_per_s"] / by[("drake", 1)]["transitions_per_s"]
            )
    result = {
        "benchmark": "generation",
        "machine": {
            "node": platform.node(),
            "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(),
            "cpus_used": 1,
        },
        "cases": cases,
        "transitions_per_s_ratios": ratios,
        "command": " ".join(sys.argv),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
