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


def measure(
    backend: str,
    episodes: int,
    cells: int,
    worlds: int,
    device: str,
    seed: int,
    overrides: dict | None = None,
) -> dict:
    """Runs inside the subprocess: generate once, return the figures."""
    from sims.config import load_generation_config
    from sims.generate import generate
    from sims.store import Dataset

    with tempfile.TemporaryDirectory() as tmp:
        cfg = load_generation_config(
            None,
            {
                "seed": seed,
                "sim.backend": backend,
                "sim.device": device,
                "sim.warp.worlds": worlds,
                "tool.cells": cells,
                "generate.episodes": episodes,
                "generate.workers": 1,
                "generate.out": f"{tmp}/data",
                "generate.episodes_per_shard": max(episodes, 1),
                **(overrides or {}),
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
        "overrides": overrides or {},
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
    ap.add_argument(
        "--variants",
        default="{}",
        help='JSON {"label": {dotted overrides}}: extra cases backend[label], e.g. '
        '\'{"mujoco[trilinear]": {"sim.mujoco.tool_dof": "trilinear"}}\'',
    )
    ap.add_argument("--_child", nargs=6, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._child:
        b, e, c, w, d, o = args._child
        print(json.dumps(measure(b, int(e), int(c), int(w), d, args.seed, json.loads(o))))
        return
    cases = []
    plan = [(b, "", {}) for b in args.backends.split(",")]
    for label, over in json.loads(args.variants).items():
        plan.append((label.partition("[")[0], label, over))
    for b, label, over in plan:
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
                    json.dumps(over),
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
            case["label"] = label or b
            cases.append(case)
            print(
                json.dumps(
                    {
                        k: case.get(k)
                        for k in (
                            "label",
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
    by = {(c["label"], c.get("worlds", 1)): c for c in cases if "error" not in c}
    ratios, cpu_ratios = {}, {}
    ref = by.get(("drake", 1))
    for (label, w), c in by.items():
        if ref is None or c is ref:
            continue
        name = f"{label}[{w}]/drake" if c["backend"] == "warp" else f"{label}/drake"
        ratios[name] = c["transitions_per_s"] / ref["transitions_per_s"]
        # per core: CPU seconds per transition (robust to other load on the machine)
        cpu_ratios[name] = (ref["cpu_s"] / ref["transitions"]) / (c["cpu_s"] / c["transitions"])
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
        "transitions_per_cpu_s_ratios": cpu_ratios,
        "command": " ".join(sys.argv),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
