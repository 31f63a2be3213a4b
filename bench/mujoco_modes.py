"""MuJoCo's tool models against Drake on identical episodes: cost and agreement per setting.

For each MuJoCo setting (tool_dof, dt, solver iterations; the contact time constant is
max(2 ms, 2·dt), as MuJoCo needs ≥ 2 dt) the same episodes run through the one episode
runner (camera, labels, validation: what generation costs per core) and are compared with
Drake's labels of the same specs (`crossval.agreement.episode_differences`). Drake runs once.

    python bench/mujoco_modes.py --episodes 20        # writes bench/results/mujoco_modes.json
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

SETTINGS = [
    {"tool_dof": "full", "dt": 0.001},
    {"tool_dof": "full", "dt": 0.002},
    {"tool_dof": "quadratic", "dt": 0.001},
    {"tool_dof": "quadratic", "dt": 0.002},
    {"tool_dof": "trilinear", "dt": 0.001},
    {"tool_dof": "trilinear", "dt": 0.002},
    {"tool_dof": "trilinear", "dt": 0.005},
    {"tool_dof": "trilinear", "dt": 0.005, "iterations": 10},
    {"tool_dof": "trilinear", "dt": 0.01},
]
METRICS = ("position_mm", "rotation_deg", "tool_force_n", "env_force_n")


def overrides(setting: dict) -> dict:
    tc = max(0.002, 2 * setting["dt"])
    out = {
        "sim.backend": "mujoco",
        "sim.mujoco.tool_dof": setting["tool_dof"],
        "sim.mujoco.dt": setting["dt"],
        "sim.mujoco.tool_solref": [tc, 1.0],
        "sim.mujoco.ground_solref": [tc, 1.0],
    }
    if "iterations" in setting:
        out["sim.mujoco.iterations"] = setting["iterations"]
    return out


def run(backend_overrides: dict, episodes: int, seed: int) -> tuple[dict, float, float]:
    """{index: steps} of the ok episodes, CPU s, simulated s."""
    from sims.backends.base import make_backend
    from sims.camera import Camera
    from sims.config import load_generation_config
    from sims.episode import run_episode
    from sims.scene import sample_episode

    cfg = load_generation_config(None, {"seed": seed, **backend_overrides})
    backend, camera = make_backend(cfg), Camera(cfg.camera)
    steps, cpu, sim = {}, 0.0, 0.0
    try:
        for i in range(episodes):
            spec = sample_episode(cfg, i)
            c0 = time.process_time()
            r = run_episode(backend, spec, camera, cfg)
            cpu += time.process_time() - c0
            if r.status == "ok":
                steps[i] = r.steps
                sim += spec.timing.settle_time + (r.num_steps - 1) * spec.timing.control_period
    finally:
        backend.close()
    return steps, cpu, sim


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="bench/results/mujoco_modes.json")
    args = ap.parse_args()
    from crossval.agreement import episode_differences, summarize

    ref, drake_cpu, drake_sim = run({"sim.backend": "drake"}, args.episodes, args.seed)
    drake = {"cpu_s": drake_cpu, "simulated_s": drake_sim, "ok": len(ref)}
    drake["cpu_s_per_simulated_s"] = drake_cpu / drake_sim
    print(json.dumps({"drake": drake}), flush=True)
    rows = []
    for setting in SETTINGS:
        steps, cpu, sim = run(overrides(setting), args.episodes, args.seed)
        common = sorted(set(steps) & set(ref))
        summary = summarize([episode_differences(ref[i], steps[i]) for i in common])
        row = {
            **setting,
            "ok": len(steps),
            "compared": len(common),
            "cpu_s": cpu,
            "simulated_s": sim,
            "cpu_s_per_simulated_s": cpu / sim,
            "speedup_vs_drake_per_core": drake["cpu_s_per_simulated_s"] / (cpu / sim),
            "vs_drake": {k: summary.get(k) for k in METRICS},
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    from importlib.metadata import version

    record = {
        "benchmark": "mujoco_modes",
        "machine": {"platform": platform.platform(), "processor": platform.processor()},
        "versions": {p: version(p) for p in ("mujoco", "drake")},
        "episodes": args.episodes,
        "seed": args.seed,
        "drake": drake,
        "settings": rows,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(record, indent=1, default=float))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    _ = np  # numpy is imported for the summaries' arrays
    main()
