"""Warp backend throughput at several world counts, with the time split, on cpu or cuda,
each measured after an untimed first batch of its size (kernel loading or compiling).

Per world count B, B different episodes (paper-sized scene: 40 control steps, tool of
`--tool-cells`, the configured camera) advance together:

- driver: end to end through the shared runner (`sims.episode.run_batch`: backend, the
  camera on the device (`sims.camera_device.DeviceCamera`), label assembly, validation) and
  the dataset writer (`sims.store.write_shard`), for B up to `--driver-max`.
- backend: the backend alone (reset/step with the runner's end-of-episode rule), its time
  split into build, solver, device label reduction, readback and host StepBatch assembly.

A whole paper-size dataset (sampling, the device, writing overlapped) is measured by
bench/gpu_dataset.py.

    python bench/warp_gpu.py --device cpu --worlds 1,16
    python bench/warp_gpu.py --device cuda --worlds 1,64,1024,4096 --check-batch
Writes (or merges its device's section into) bench/results/warp_gpu.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import platform
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._episodes import backend_split, episode_counts
from bench._episodes import check_batch as check_batch_of


def _config(device: str, worlds: int, cells: int, steps: int):
    from sims.config import load_generation_config

    return load_generation_config(
        None,
        {
            "sim.backend": "warp",
            "sim.device": device,
            "sim.warp.worlds": worlds,
            "tool.cells": cells,
            "policy.max_steps": steps,
        },
    )


def _sample(cfg, n: int, pool: ProcessPoolExecutor | None) -> tuple[list, float]:
    from sims.scene import sample_episode

    t = time.perf_counter()
    if pool is None or n < 64:
        specs = [sample_episode(cfg, i) for i in range(n)]
    else:
        specs = list(pool.map(_sample_one, [(cfg, i) for i in range(n)], chunksize=64))
    return specs, time.perf_counter() - t


def _sample_one(args):
    from sims.scene import sample_episode

    return sample_episode(*args)


class _TimedCamera:
    """The shared camera, with the time it spends counted."""

    def __init__(self, camera):
        self.camera, self.seconds, self.clouds = camera, 0.0, 0

    def capture(self, vertices, triangles, rng):
        t = time.perf_counter()
        try:
            return self.camera.capture(vertices, triangles, rng)
        finally:
            self.seconds += time.perf_counter() - t
            self.clouds += 1


def run_driver(cfg, specs, device_camera: bool = True) -> dict[str, Any]:
    """End to end through the shared driver and the dataset writer; the camera on the
    device (`sims.camera_device.DeviceCamera`) or, with `device_camera` False, the host's."""
    from sims.backends.base import make_backend
    from sims.camera import Camera
    from sims.camera_device import DeviceCamera
    from sims.episode import run_batch
    from sims.store import config_digest, write_shard
    from sims.tool import Tool

    backend = make_backend(cfg)
    if device_camera:
        camera = DeviceCamera(
            cfg.camera, Tool.from_spec(specs[0]).surface_triangles, cfg.sim.device
        )
    else:
        camera = _TimedCamera(Camera(cfg.camera))
    t0 = time.perf_counter()
    results = run_batch(backend, specs, camera, cfg)
    t1 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        digest = config_digest(cfg.model_dump(mode="json"))
        write_shard(Path(tmp) / "shard-00000.h5", 0, digest, results)
    t2 = time.perf_counter()
    st = backend.timings()
    backend_s = st["build"] + st["solver"] + st["readback"] + st["labels"]
    camera_s = camera.take_seconds() if device_camera else camera.seconds
    counts = episode_counts(results)
    wall = t2 - t0
    out = {
        "mode": "driver",
        "camera": "device" if device_camera else "host",
        **counts,
        "rejected": sum(r.status != "ok" for r in results),
        "wall_s": wall,
        "split_s": {
            **backend_split(st),
            "camera": camera_s,
            "driver_host_labels": (t1 - t0) - backend_s - camera_s,
            "writing": t2 - t1,
        },
        "transitions_per_s": counts["transitions"] / wall,
        "in_contact_transitions_per_s": counts["in_contact_transitions"] / wall,
    }
    backend.close()
    return out


def run_backend(cfg, specs, label_split_steps: int = 2) -> dict[str, Any]:
    """The backend alone through the one episode runner without a camera (states and labels,
    the driver's end-of-episode rule)."""
    from sims.backends.base import make_backend
    from sims.episode import run_batch

    backend = make_backend(cfg)
    t0 = time.perf_counter()
    results = run_batch(backend, specs, None, cfg)
    wall = time.perf_counter() - t0
    st = backend.timings()
    # Device label kernels: a fresh batch in contact (no world frozen), periods with and
    # without the label kernels in the graph.
    label_s = {"with": float("nan"), "without": float("nan")}
    horizon = max(s.actions.shape[0] for s in specs)
    if label_split_steps:
        b = len(specs)
        backend.reset(specs)
        for t in range(min(3, horizon)):
            backend.step(np.stack([s.actions[t] for s in specs]), np.ones(b, bool))
        label_s = backend.label_kernel_seconds(label_split_steps)
    counts = episode_counts(results)
    out = {
        "mode": "backend",
        "episodes": len(specs),
        **counts,
        "wall_s": wall,
        "split_s": {
            **backend_split(st),
            "other": wall - st["build"] - st["solver"] - st["readback"] - st["labels"],
        },
        "device_label_kernels_per_period_s": label_s,
        "substeps": st["substeps"],
        "periods": st["substeps"] / st["substeps_per_period"],
        "transitions_per_s": counts["transitions"] / wall,
        "stepping_transitions_per_s": counts["transitions"] / (wall - st["build"]),
    }
    out["device_label_fraction"] = (label_s["with"] - label_s["without"]) / max(
        label_s["with"], 1e-12
    )
    backend.close()
    return out


def check_batch(device: str, cells: int) -> dict[str, Any]:
    """The same 3 episodes alone and batched on this device: largest label differences, and
    a diverging world among them."""
    return check_batch_of(_config(device, 3, cells, 10))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--worlds", default="1,16")
    ap.add_argument("--tool-cells", type=int, default=3)
    ap.add_argument("--steps", type=int, default=40, help="control steps per episode")
    ap.add_argument("--driver-max", type=int, default=4096, help="largest B run end to end")
    ap.add_argument("--check-batch", action="store_true", help="batched vs alone on the device")
    ap.add_argument("--out", default="bench/results/warp_gpu.json")
    args = ap.parse_args()

    import newton
    import warp as wp

    workers = os.cpu_count() or 1
    section: dict[str, Any] = {
        "device": args.device,
        "device_name": str(wp.get_device(args.device).name)
        if args.device != "cpu"
        else platform.processor() or platform.machine(),
        "cpu_count": workers,
        "warp": wp.__version__,
        "newton": newton.__version__,
        "tool_cells": args.tool_cells,
        "steps_per_episode": args.steps,
        "cases": [],
    }
    t = time.perf_counter()
    _ = run_backend(
        _config(args.device, 1, args.tool_cells, 2),
        _sample(_config(args.device, 1, args.tool_cells, 2), 1, None)[0],
        1,
    )
    section["warmup_s (kernel load or compile)"] = time.perf_counter() - t
    print(f"warm-up {section['warmup_s (kernel load or compile)']:.1f} s", flush=True)
    sample_s_per_episode = []
    # spawn, not fork: the parent holds a CUDA context
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        for b in [int(x) for x in args.worlds.split(",")]:
            cfg = _config(args.device, b, args.tool_cells, args.steps)
            specs, ts = _sample(cfg, b, None if b < 64 else pool)
            # Untimed first batch of this size: Warp compiles per thread-block size, and on
            # CUDA Newton picks block sizes from the body count (cached on disk afterwards).
            t = time.perf_counter()
            short = [dataclasses.replace(x, actions=x.actions[:2]) for x in specs]
            run_backend(cfg, short, label_split_steps=0)
            first_use = time.perf_counter() - t
            if b < 64:
                sample_s_per_episode.append(ts / b)
            if b <= args.driver_max:
                case = {"worlds": b, **run_driver(cfg, specs)}
                section["cases"].append(case)
                print(
                    json.dumps(
                        {k: case[k] for k in ("worlds", "mode", "transitions_per_s", "wall_s")}
                    ),
                    flush=True,
                )
            case = run_backend(cfg, specs)
            case = {"worlds": b, "first_batch_of_this_size_s": first_use, **case}
            section["cases"].append(case)
            _save(args, section)  # partial results survive a later failure or time-out
            print(
                json.dumps({k: case[k] for k in ("worlds", "mode", "transitions_per_s", "wall_s")}),
                flush=True,
            )
    section["sampling_s_per_episode_single_core"] = float(np.mean(sample_s_per_episode))
    _save(args, section)
    if args.check_batch:
        section["batch_check"] = check_batch(args.device, args.tool_cells)
    path = _save(args, section)
    print(f"wrote {path}")


def _save(args, section: dict[str, Any]) -> Path:
    """Write (or merge) this device's section into the result file."""
    key = "cuda" if args.device.startswith("cuda") else "cpu"
    path = Path(args.out)
    result = json.loads(path.read_text()) if path.exists() else {"benchmark": "warp_gpu"}
    result[key] = section
    result["command_" + key] = " ".join(sys.argv)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1, default=float))
    return path


if __name__ == "__main__":
    main()
