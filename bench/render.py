"""Rendering speed of `drc render`: a 40-step episode (41 frames) drawn and written as MP4,
GIF and a Rerun recording, on one CPU core, against the episode's simulated time -> JSON.

    python bench/render.py [--out bench/results/render.json] [--data DIR] [--reps 3]

Without --data it first simulates a push and a pivot (default scene, MuJoCo, 40 steps) into
a temporary dataset. The process (and the ffmpeg it starts) is pinned to one core, with
BLAS/OpenMP threads = 1. Times are the best of --reps runs of each stage in this process;
`cli_cold_s` is one whole command in a fresh interpreter (start-up and imports included).
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._machine import machine  # noqa: E402

RENDER_PACKAGES = ("numpy", "matplotlib", "pillow", "imageio", "imageio-ffmpeg", "rerun-sdk")

CLI = (
    "import argparse, sys; from drc.commands.viz import register; "
    "p = argparse.ArgumentParser(prog='drc'); register(p.add_subparsers(dest='command')); "
    "a = p.parse_args(sys.argv[1:]); sys.exit(a.run(a))"
)
"""`drc render ...` through the command's own parser (as `drc.cli` registers it)."""


def pin_one_core() -> int:
    core = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
    return core


def make_data(root: Path) -> Path:
    from sims.config import load_generation_config
    from sims.generate import generate

    cfg = load_generation_config(
        None,
        {
            "sim.backend": "mujoco",
            "generate.episodes": 2,
            "generate.workers": 1,
            "generate.out": str(root),
        },
    )
    generate(cfg, progress=False, log=lambda s: None)
    return root


def best(fn, reps: int) -> float:
    out = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        out = min(out, time.perf_counter() - t)
    return out


def bench_episode(data: Path, index: int, tmp: Path, reps: int) -> dict:
    from viz.config import RenderConfig
    from viz.episode import load_episode
    from viz.render import EpisodeAnimation, render
    from viz.rerun_log import write_rerun

    view = load_episode(data, index)
    st = view.steps
    cfg = RenderConfig()
    n = view.num_steps
    sim_time = float(st["time"][-1] - st["time"][0])
    load_s = best(lambda: load_episode(data, index), reps)

    def frames_only() -> None:
        anim = EpisodeAnimation([view], cfg)
        for _ in anim.frames():
            pass

    stages = {
        "load_s": load_s,
        "frames_only_s": best(frames_only, reps),
        "mp4_s": best(lambda: render([view], tmp / "ep.mp4", cfg), reps),
        "gif_s": best(lambda: render([view], tmp / "ep.gif", cfg), reps),
        "rrd_s": best(lambda: write_rerun([view], tmp / "ep.rrd", cfg), reps),
    }
    cmd = [sys.executable, "-c", CLI, "render", str(data), "--episode", str(index)]
    cmd += ["--out", str(tmp / "cli.mp4"), "--overwrite"]
    t = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, cwd=ROOT)
    stages["cli_cold_s"] = time.perf_counter() - t
    return {
        "episode": index,
        "primitive": view.metadata["primitive"],
        "shape": view.metadata["shape"],
        "steps": n - 1,
        "frames": n,
        "simulated_time_s": sim_time,
        **stages,
        "mp4_vs_simulated": stages["mp4_s"] / sim_time,
        "gif_vs_simulated": stages["gif_s"] / sim_time,
        "ms_per_frame_drawn": 1e3 * stages["frames_only_s"] / n,
        "mp4_under_simulated_time": stages["mp4_s"] < sim_time,
        "gif_under_simulated_time": stages["gif_s"] < sim_time,
        "frame_size_px": [cfg.width, cfg.height],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "render.json"))
    ap.add_argument("--data", help="dataset with 40-step episodes (default: simulate two)")
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    core = pin_one_core()
    result = {"machine": machine(RENDER_PACKAGES, pinned_core=core, threads=1)}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = Path(args.data) if args.data else make_data(tmp / "data")
        from sims.store import Dataset

        eps = [
            int(m["index"])
            for m in Dataset(data).metadata()
            if m["status"] == "ok" and m["num_steps"] == 41
        ]
        if not eps:
            sys.exit(f"{data} has no 40-step episode")
        result["episodes"] = [bench_episode(data, i, tmp, args.reps) for i in eps[:2]]
    result["machine"]["loadavg_end"] = list(os.getloadavg())
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2))
    for e in result["episodes"]:
        print(
            f"episode {e['episode']} ({e['primitive']}, {e['frames']} frames, simulated "
            f"{e['simulated_time_s']:.2f} s): draw {e['frames_only_s']:.2f} s, MP4 "
            f"{e['mp4_s']:.2f} s, GIF {e['gif_s']:.2f} s, .rrd {e['rrd_s']:.2f} s, "
            f"cold CLI {e['cli_cold_s']:.2f} s"
        )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
