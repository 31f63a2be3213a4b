"""Training throughput: windows (and transitions) per second of one optimizer step of the
full model (encoder on all T+1 observations, latent rollout, heads, every loss, AdamW),
on CPU and on CUDA when available, and the validation loss each mode reaches at equal steps
(so a faster mode shows it trains the same). Writes bench/results/training.json (atomically).

    python bench/training.py                      # synthetic dataset, 256-point clouds
    python bench/training.py --dataset runs/quickstart/data --devices cpu,cuda
    python bench/training.py --devices cuda --modes before,after --batch-size 64,1024,4096
    python bench/training.py --devices cpu --threads 1 --models crossval --env-cqp-weight 0,1

The result file keeps one entry per (machine, model preset, mode, device, threads, batch): a run on
another machine (e.g. a GPU host) adds its entries instead of replacing this machine's.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import socket
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._machine import cpu_model  # noqa: E402

RESULT = ROOT / "bench" / "results" / "training.json"
WARMUP_STEPS = 5
SYNTHETIC_EPISODES = 24
SYNTHETIC_STEPS = 20
CLOUD_POINTS = 256
"""Points per cloud, as the default camera config (camera.points)."""
VAL_FRACTION = 0.2
"""Episodes held out to score each mode's model after its steps."""
PRESETS = {
    "default": {},
    "cpu-small": {"cloud_points": 64, "point_widths": (32, 64, 128), "hidden": 128},
    "crossval": {
        "cloud_points": 64,
        "point_widths": (32, 64, 128),
        "hidden": 128,
        "latent_size": 32,
        "head_hidden": 64,
    },
}
"""Model sizes timed: the default (paper-like) one, the one suggested for 2-core CPUs and the
narrow one of docs/results/crossval-calibrated (and docs/results/env-cqp)."""


MODES = {
    "before": {"precision": "fp32", "compile": False},
    "after": {"precision": "bf16", "compile": True},
}
"""Training step settings timed. before: the loop as it was — float32, eager, multi-tensor
AdamW, the logged losses read back to the host every step (one GPU sync per step). after:
`train.precision = "bf16"`, `train.compile = true`, fused AdamW on CUDA, losses kept on the
device between log lines (what `drc train` does now with those two fields)."""


def bench_device(
    ws,
    val_ws,
    norm,
    device: str,
    threads: int,
    batch: int,
    steps: int,
    preset: str = "default",
    mode: str = "before",
    env_cqp_weight: float = 0.0,
) -> dict:
    """Time `steps` optimizer steps of `learning.train.TrainStep` (after warm-up, which
    includes any compilation) on one device, then score the model on the validation windows
    `val_ws` (float32, every mode alike): the same seeds give every mode the same initial
    weights and batches, so modes at one batch size compare at equal steps. With
    `env_cqp_weight` > 0 the step adds the env-force loss through the CQP
    (`learning.losses.env_cqp_loss`). Returns the figures, CPU seconds (process time, robust
    to other load) beside wall seconds."""
    import torch

    from learning.config import TrainConfig
    from learning.distributed import LossModule
    from learning.losses import physical_scales
    from learning.model import build_model
    from learning.train import SELECT_KEY, DeviceWindows, TrainStep, evaluate_losses, make_optimizer

    dev = torch.device(device)
    if dev.type == "cpu":
        torch.set_num_threads(threads or os.cpu_count() or 1)
    settings = MODES[mode] if dev.type == "cuda" else {**MODES[mode], "compile": False}
    tc = TrainConfig(batch_size=batch, **PRESETS[preset], **settings, env_cqp_weight=env_cqp_weight)
    data = DeviceWindows(ws, dev, cqp=env_cqp_weight > 0)
    torch.manual_seed(0)
    model = build_model(tc).to(dev)
    if mode == "before":
        opt = torch.optim.AdamW(model.parameters(), lr=tc.lr, foreach=True)
    else:
        opt = make_optimizer(model, tc)
    scales = physical_scales(norm, dev)
    step = TrainStep(LossModule(model, tc, scales), model, opt, tc)
    gen = torch.Generator().manual_seed(0)

    def one() -> None:
        rows = torch.randint(0, len(data), (batch,), generator=gen)
        logged, _ = step(data.batch(rows, tc.cloud_points, gen), tc.lr)
        if mode == "before":
            logged.tolist()

    def sync() -> None:
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    t0 = time.perf_counter()
    for _ in range(WARMUP_STEPS):
        one()
    sync()
    warmup_s = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        one()
    sync()
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    val = evaluate_losses(model, DeviceWindows(val_ws, dev, cqp=env_cqp_weight > 0), tc, scales)
    horizon = ws.horizon
    return {
        "model": preset,
        "mode": mode,
        "env_cqp_weight": env_cqp_weight,
        "precision": tc.precision,
        "compile": tc.compile,
        "device": device,
        "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else cpu_model(),
        "threads": torch.get_num_threads() if dev.type == "cpu" else None,
        "batch_size": batch,
        "horizon": horizon,
        "cloud_points": tc.cloud_points or int(ws.arrays["cloud"].shape[1]),
        "parameters": sum(p.numel() for p in model.parameters()),
        "warmup_steps": WARMUP_STEPS,
        "warmup_s": warmup_s,
        "steps": steps,
        "ms_per_step": 1e3 * dt / steps,
        "windows_per_s": batch * steps / dt,
        "cpu_ms_per_window": 1e3 * cpu / (batch * steps),
        "transitions_per_s": batch * horizon * steps / dt,
        "val_loss": val[SELECT_KEY],
        "val_loss_after_steps": WARMUP_STEPS + steps,
    }


def _median_entry(runs: list[dict]) -> dict:
    """The run with the median CPU time per window of repeated timings of one configuration,
    with every repeat's CPU ms/window and windows/s beside it."""
    ordered = sorted(runs, key=lambda r: r["cpu_ms_per_window"])
    out = dict(ordered[(len(ordered) - 1) // 2])
    out["repeats_cpu_ms_per_window"] = [r["cpu_ms_per_window"] for r in runs]
    out["repeats_windows_per_s"] = [r["windows_per_s"] for r in runs]
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", help="a drc dataset (default: a synthetic one, 256 points)")
    p.add_argument("--devices", default="cpu,cuda", help="comma list; cuda skipped if absent")
    p.add_argument("--threads", default="1,0", help="CPU thread counts; 0 = all cores")
    p.add_argument("--batch-size", default="64", help="comma list of batch sizes")
    p.add_argument("--modes", default="before", help=f"comma list of {', '.join(MODES)}")
    p.add_argument("--steps", type=int, default=20, help="timed steps per configuration")
    p.add_argument("--cuda-steps", type=int, default=200, help="timed steps on CUDA")
    p.add_argument("--models", default="default,cpu-small", help=f"of {', '.join(PRESETS)}")
    p.add_argument(
        "--env-cqp-weight", default="0", help="comma list of train.env_cqp_weight values timed"
    )
    p.add_argument("--repeats", type=int, default=1, help="timings per configuration (median)")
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
            val_fraction=VAL_FRACTION,
            test_fraction=0.0,
            split_seed=0,
            max_force=0.0,
        )
        splits, norm, _ = load_splits(root, split_cfg, which=("train", "val"))
    ws, val_ws = splits["train"], splits["val"]
    configs = []
    for device in args.devices.split(","):
        if device.startswith("cuda") and not torch.cuda.is_available():
            print(f"{device}: not available, skipped")
            continue
        for preset, threads, mode, batch, cqp in itertools.product(
            args.models.split(","),
            [int(t) for t in args.threads.split(",")] if device == "cpu" else [0],
            args.modes.split(","),
            [int(b) for b in args.batch_size.split(",")],
            [float(w) for w in args.env_cqp_weight.split(",")],
        ):
            configs.append((device, threads, batch, preset, mode, cqp))
    timings: dict[tuple, list[dict]] = {c: [] for c in configs}
    for _ in range(args.repeats):  # configurations side by side in every repeat
        for c in configs:
            device, threads, batch, preset, mode, cqp = c
            steps = args.cuda_steps if device.startswith("cuda") else args.steps
            r = bench_device(ws, val_ws, norm, device, threads, batch, steps, preset, mode, cqp)
            timings[c].append(r)
            print(
                f"{preset:9s} {mode:6s} cqp {cqp:g} {device:6s} threads {r['threads']!s:>4s}: "
                f"{r['windows_per_s']:9.1f} windows/s ({r['ms_per_step']:.1f} ms/step, "
                f"{r['cpu_ms_per_window']:.3f} CPU ms/window, batch {batch}, warm-up "
                f"{r['warmup_s']:.1f} s; val loss {r['val_loss']:.4g} after "
                f"{r['val_loss_after_steps']})"
            )
    results = [_median_entry(rs) for rs in timings.values()]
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
            r.get("mode", "before"),
            r.get("env_cqp_weight", 0.0),
            r["device"],
            r["threads"],
            r["batch_size"],
        )

    mine = {key(run, r) for r in results}
    kept = []
    for old in runs:
        old["results"] = [r for r in old.get("results", []) if key(old, r) not in mine]
        if old["results"]:
            kept.append(old)
    doc = {
        "benchmark": "training",
        "what": "optimizer steps (learning.train.TrainStep) of the model and losses on "
        "batches of horizon-4 windows already on the device; windows/s = batch × steps / "
        "wall seconds; cpu_ms_per_window: process CPU time per window; mode: "
        "bench/training.py MODES; env_cqp_weight: train.env_cqp_weight (env-force loss "
        "through the CQP); with repeats, the median-CPU-time repeat, all repeats listed; "
        "val_loss: the selection loss on held-out windows after val_loss_after_steps steps "
        "(same seeds, so modes at one batch size compare at equal steps)",
        "runs": [*kept, run],
    }
    tmp_path = out.with_name(out.name + ".tmp")
    tmp_path.write_text(json.dumps(doc, indent=1))
    os.replace(tmp_path, out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
