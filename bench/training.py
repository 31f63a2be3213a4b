"""Training throughput: windows (and transitions) per second of one optimizer step of the
full model (encoder on all T+1 observations, latent rollout, heads, every loss, AdamW),
on CPU and on CUDA when available. Writes bench/results/training.json (atomically).

    python bench/training.py                      # synthetic dataset, 256-point clouds
    python bench/training.py --dataset runs/quickstart/data --devices cpu,cuda

The result file keeps one entry per (machine, model preset, device, threads): a run on
another machine (e.g. a GPU host) adds its entries instead of replacing this machine's.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

RESULT = ROOT / "bench" / "results" / "training.json"
WARMUP_STEPS = 5
SYNTHETIC_EPISODES = 24
SYNTHETIC_STEPS = 20
CLOUD_POINTS = 256
"""Points per cloud, as the default camera config (camera.points)."""
PRESETS = {
    "default": {},
    "cpu-small": {"cloud_points": 64, "point_widths": (32, 64, 128), "hidden": 128},
}
"""Model sizes timed: the default (paper-like) one and the one suggested for 2-core CPUs."""


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def bench_device(
    ws, norm, device: str, threads: int, batch: int, steps: int, preset: str = "default"
) -> dict:
    """Time `steps` optimizer steps (after warm-up) on one device; returns the figures."""
    import torch

    from learning.config import TrainConfig
    from learning.losses import compute_losses, physical_scales
    from learning.model import build_model
    from learning.train import DeviceWindows

    dev = torch.device(device)
    if dev.type == "cpu":
        torch.set_num_threads(threads or os.cpu_count() or 1)
    tc = TrainConfig(batch_size=batch, **PRESETS[preset])
    data = DeviceWindows(ws, dev)
    torch.manual_seed(0)
    model = build_model(tc).to(dev)
    opt = torch.optim.AdamW(model.parameters(), lr=tc.lr, foreach=True)
    scales = physical_scales(norm, dev)
    gen = torch.Generator().manual_seed(0)

    def step() -> None:
        rows = torch.randint(0, len(data), (batch,), generator=gen)
        loss, _ = compute_losses(model, data.batch(rows, tc.cloud_points, gen), tc, scales)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
        opt.step()

    def sync() -> None:
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    for _ in range(WARMUP_STEPS):
        step()
    sync()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    sync()
    dt = time.perf_counter() - t0
    horizon = ws.horizon
    return {
        "model": preset,
        "device": device,
        "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else cpu_model(),
        "threads": torch.get_num_threads() if dev.type == "cpu" else None,
        "batch_size": batch,
        "horizon": horizon,
        "cloud_points": tc.cloud_points or int(ws.arrays["cloud"].shape[1]),
        "parameters": sum(p.numel() for p in model.parameters()),
        "steps": steps,
        "ms_per_step": 1e3 * dt / steps,
        "windows_per_s": batch * steps / dt,
        "transitions_per_s": batch * horizon * steps / dt,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", help="a drc dataset (default: a synthetic one, 256 points)")
    p.add_argument("--devices", default="cpu,cuda", help="comma list; cuda skipped if absent")
    p.add_argument("--threads", default="1,0", help="CPU thread counts; 0 = all cores")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--steps", type=int, default=20, help="timed steps per configuration")
    p.add_argument("--cuda-steps", type=int, default=200, help="timed steps on CUDA")
    p.add_argument("--models", default=",".join(PRESETS), help=f"of {', '.join(PRESETS)}")
    p.add_argument("--out", default=str(RESULT))
    args = p.parse_args(argv)

    import torch

    from learning.config import TrainConfig
    from learning.data import load_splits
    from learning.synthetic import write_synthetic_dataset
    from learning.train import versions

    with tempfile.TemporaryDirectory() as tmp:
        root = args.dataset or write_synthetic_dataset(
            Path(tmp) / "data",
            episodes=SYNTHETIC_EPISODES,
            num_steps=SYNTHETIC_STEPS,
            cloud_points=CLOUD_POINTS,
        )
        split_cfg = TrainConfig(
            horizon=4,
            contact_height=2e-3,
            val_fraction=0.0,
            test_fraction=0.0,
            split_seed=0,
            max_force=0.0,
        )
        splits, norm, _ = load_splits(root, split_cfg, which=("train",))
    ws = splits["train"]
    results = []
    for device in args.devices.split(","):
        if device.startswith("cuda") and not torch.cuda.is_available():
            print(f"{device}: not available, skipped")
            continue
        for preset in args.models.split(","):
            for threads in [int(t) for t in args.threads.split(",")] if device == "cpu" else [0]:
                steps = args.cuda_steps if device.startswith("cuda") else args.steps
                r = bench_device(ws, norm, device, threads, args.batch_size, steps, preset)
                results.append(r)
                print(
                    f"{preset:9s} {device:6s} threads {r['threads']!s:>4s}: "
                    f"{r['windows_per_s']:9.1f} windows/s ({r['transitions_per_s']:9.1f} "
                    f"transitions/s, {r['ms_per_step']:.1f} ms/step, batch {r['batch_size']})"
                )
    host = socket.gethostname()
    machine = {
        **versions(),
        "host": host,
        "cpu_model": cpu_model(),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }
    run = {
        "host": host,
        "machine": machine,
        "timestamp": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "dataset": str(
            args.dataset
            or f"synthetic ({SYNTHETIC_EPISODES} episodes × "
            f"{SYNTHETIC_STEPS} steps, {CLOUD_POINTS} points)"
        ),
        "windows": len(ws),
        "results": results,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    runs = []
    if out.exists():
        try:
            runs = json.loads(out.read_text()).get("runs", [])
        except (json.JSONDecodeError, AttributeError):
            runs = []

    def key(machine_of: dict, r: dict) -> tuple:
        m = machine_of.get("machine", {})
        return (
            m.get("host"),
            m.get("cpu_model"),
            m.get("gpu"),
            r.get("model", "default"),
            r["device"],
            r["threads"],
        )

    mine = {key(run, r) for r in results}
    kept = []
    for old in runs:
        old["results"] = [r for r in old.get("results", []) if key(old, r) not in mine]
        if old["results"]:
            kept.append(old)
    doc = {
        "benchmark": "training",
        "what": "optimizer steps of the full model and losses on batches of horizon-4 "
        "windows already on the device; windows/s = batch × steps / seconds",
        "runs": [*kept, run],
    }
    tmp_path = out.with_name(out.name + ".tmp")
    tmp_path.write_text(json.dumps(doc, indent=1))
    os.replace(tmp_path, out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
