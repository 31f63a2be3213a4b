"""Where a MuJoCo substep's work goes: Newton iterations, contacts and constraint rows per
substep of default episodes, and the share of CPU time inside `mj_step`.

The backend runs each control period through `mujoco.rollout`, which hides the solver's
counters; here the same substeps run as an `mj_step` loop (bitwise the same steps, as the
backend's docstring says), reading `solver_niter`, `ncon` and `nefc` after each.

    python bench/mujoco_solver.py --episodes 6 --out bench/results/mujoco_solver.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._machine import machine  # noqa: E402


def _summary(values: list[float]) -> dict[str, float]:
    v = np.asarray(values, dtype=float)
    return {
        "mean": float(v.mean()),
        "median": float(np.median(v)),
        "p99": float(np.percentile(v, 99)),
        "max": float(v.max()),
    }


def measure(episodes: int, config: str | None) -> dict:
    """Run `episodes` default episodes with an mj_step loop per period; their counters."""
    import mujoco

    import sims.backends.mujoco_flex as flex
    from drc.config import load_config
    from sims.backends.base import make_backend
    from sims.camera import Camera
    from sims.episode import run_batch
    from sims.scene import sample_episode

    counts: dict[str, list[float]] = {"newton_iterations": [], "contacts": [], "rows": []}
    step_cpu = [0.0]

    def stepped(self: flex.MujocoFlexBackend, nstep: int) -> np.ndarray:
        m, d = self.model, self.data
        rows = np.empty((nstep, m.nsensordata))
        for k in range(nstep):
            t0 = time.process_time()
            mujoco.mj_step(m, d)
            step_cpu[0] += time.process_time() - t0
            rows[k] = d.sensordata
            counts["newton_iterations"].append(int(d.solver_niter[0]))
            counts["contacts"].append(d.ncon)
            counts["rows"].append(d.nefc)
        return rows

    flex.MujocoFlexBackend._advance = stepped
    cfg = load_config(config, {})
    backend = make_backend(cfg)
    specs = [sample_episode(cfg, i) for i in range(episodes)]
    t0 = time.process_time()
    run_batch(backend, specs, Camera(cfg.camera), cfg)
    total = time.process_time() - t0
    return {
        "episodes": episodes,
        "substeps": len(counts["contacts"]),
        "iterations_cap": cfg.sim.mujoco.iterations,
        "solver": cfg.sim.mujoco.solver,
        "cpu_s": total,
        "mj_step_cpu_s": step_cpu[0],
        "mj_step_share": step_cpu[0] / total,
        "mj_step_ms": 1e3 * step_cpu[0] / max(len(counts["contacts"]), 1),
        **{k: _summary(v) for k, v in counts.items()},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--config", default=None, help="a drc config (default: the defaults)")
    ap.add_argument("--out", default=str(ROOT / "bench/results/mujoco_solver.json"))
    args = ap.parse_args()
    result = {
        "benchmark": "mujoco_solver",
        "machine": machine(["mujoco", "numpy"]),
        "config": args.config,
        **measure(args.episodes, args.config),
    }
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "machine"}, indent=1))


if __name__ == "__main__":
    main()
