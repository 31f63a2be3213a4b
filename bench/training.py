"""Training throughput before and after grouped batches, and what each trains to: windows
per second of optimizer steps of the full model (encoder, latent rollout, heads, every
loss, AdamW, the batch's assembly included) and the validation loss after the same number
of windows from the same initial weights. Writes bench/results/training.json (atomically).

    python bench/training.py --modes before,after --baseline-ref e7e2747 --threads 1,2
    python bench/training.py --dataset runs/learning/data/mujoco-240 --models cpu-small
    python bench/training.py --devices cuda --modes after --batch-size 64,1024
    python bench/training.py --merge a.json b.json    # runs made side by side, into RESULT
    python bench/training.py --modes after --models crossval --threads 1 \
        --dataset runs/cqp/data/tiny --env-cqp-weight 0,1    # the CQP loss's cost

Modes (MODES): `before` times the training step of the commit `--baseline-ref` — every
window's T+1 observations encoded, batches of uniformly shuffled windows — from a temporary
`git worktree` of it, so no old code path is kept here; `after` times this checkout's
grouped batches (learning.batches), from a worktree of HEAD. Each configuration runs in a
child process of its own
(`--child`, the code under test first on sys.path, OMP threads fixed), once per seed of
`--seeds`, the modes interleaved; each seed gives both modes the same initial weights, so
their validation losses compare pairwise; the JSON holds every seed's figures and the
medians of the rates. `--env-cqp-weight 0,1` also times `after` with the env-force loss
through the CQP (train.env_cqp_weight = 1; the variant `after+cqp1`), interleaved with the
others per seed, and gives its cost per window against `after` (`vs_env_cqp_0`).

Times: CPU seconds of the child process (`time.process_time`, robust to other jobs on a
shared machine) and wall seconds; windows_per_cpu_s = windows / CPU s. With one thread
that is the rate of one dedicated core; `projection` also gives the time of
PROJECTION_WINDOWS windows (the paper's 50 epochs of 262,780) at each rate, assuming a
dedicated machine (threads × CPU s = wall s).

The result file keeps one entry per (machine, dataset, model preset, mode, env-CQP weight,
group size, device, threads, batch):
a run on another machine (e.g. a GPU host) adds its entries instead of replacing these.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if "--child" in sys.argv:  # the code under test (a baseline worktree) comes first
    sys.path.insert(0, sys.argv[sys.argv.index("--child") + 1])
else:
    sys.path.insert(0, str(ROOT))

RESULT = ROOT / "bench" / "results" / "training.json"
SYNTHETIC_EPISODES = 24
SYNTHETIC_STEPS = 40
"""Steps per synthetic episode: as many as a generated one (`policy.num_steps`), so an
episode holds as many overlapping windows as real data does."""
CLOUD_POINTS = 256
"""Points per cloud, as the default camera config (camera.points)."""
VAL_FRACTION = 0.2
"""Episodes held out to score each mode's model after its steps."""
SEEDS = "0,1,2"
"""Model initializations and batch orders (`--seeds`): per seed, equal windows from equal
weights in every mode."""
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
"""Model sizes timed: the default (paper-sized) one, the narrow one for 2-core CPUs, and the
narrower one of docs/results/crossval-calibrated and docs/results/env-cqp."""
MODES = {
    "before": "per-window encoding: each window's T+1 observations encoded, batches of "
    "uniformly shuffled windows (the training step of --baseline-ref, from a git worktree)",
    "after": "grouped batches: runs of consecutive windows of several episodes, each "
    "distinct observation encoded once (learning.batches), and the PointNet's max-pool "
    "backward through its winners only (learning.model._LinearMax); this checkout's HEAD, "
    "from a git worktree",
}
"""What each mode times."""
PROJECTION_WINDOWS = 50 * 262_780
"""The paper's training budget: 50 epochs of its 262,780 training transitions."""


# ----------------------------------------------------------------------------- child
def _before_batches(ws: Any, tc: Any, device: Any) -> Any:
    """Batches as the baseline's training loop draws them (learning.train at
    --baseline-ref): a seeded permutation of all windows per epoch, per-window tensors."""
    import math

    import torch

    from learning.train import BATCH_SEED_STRIDE, EPOCH_SEED_STRIDE, DeviceWindows

    data, epoch = DeviceWindows(ws, device), 0
    while True:
        seed = tc.seed * EPOCH_SEED_STRIDE + epoch
        order = torch.randperm(len(data), generator=torch.Generator().manual_seed(seed))
        for b in range(math.ceil(len(data) / tc.batch_size)):
            rows = order[b * tc.batch_size : (b + 1) * tc.batch_size]
            gen = torch.Generator().manual_seed(seed * BATCH_SEED_STRIDE + b)
            yield len(rows), data.batch(rows, tc.cloud_points, gen)
        epoch += 1


def _after_batches(ws: Any, tc: Any, device: Any) -> Any:
    """Batches as this checkout's training loop draws them (learning.batches)."""
    import torch

    from learning.batches import DeviceWindows
    from learning.train import BATCH_SEED_STRIDE, EPOCH_SEED_STRIDE, window_draw

    cqp = {"cqp": True} if getattr(tc, "env_cqp_weight", 0.0) else {}
    data, draw, epoch = (
        DeviceWindows(ws, device, **cqp),
        window_draw(ws, tc, lambda s: None),
        0,
    )
    while True:
        rows = draw.epoch_rows(epoch)
        for b in range(draw.batches):
            mine = draw.batch_rows(rows, b)
            seed = (tc.seed * EPOCH_SEED_STRIDE + epoch) * BATCH_SEED_STRIDE + b
            yield (
                len(mine),
                data.batch(mine, tc.cloud_points, torch.Generator().manual_seed(seed)),
            )
        epoch += 1


def _encoded_per_window(batch: dict, windows: int) -> float:
    """Observations the encoder runs on per window of a batch."""
    return batch["cloud"].shape[0] / windows if "index" in batch else batch["cloud"].shape[1]


def child(spec: dict[str, Any]) -> dict[str, Any]:
    """Train `spec["steps"]` timed steps (after `warmup` untimed ones) of one mode and
    configuration, then score the model on the validation windows; returns the figures."""
    import torch

    from learning.config import TrainConfig
    from learning.data import load_splits
    from learning.distributed import LossModule
    from learning.losses import physical_scales
    from learning.model import build_model
    from learning.train import (
        SELECT_KEY,
        TrainStep,
        evaluate_losses,
        lr_at,
        make_optimizer,
    )

    torch.set_num_threads(spec["threads"])
    device = torch.device(spec["device"])
    fields = {
        **PRESETS[spec["model"]],
        "batch_size": spec["batch_size"],
        "seed": spec["seed"],
    }
    fields |= {"warmup_steps": spec["lr_warmup"], "precision": "fp32", "compile": False}
    if spec.get("lr"):
        fields["lr"] = spec["lr"]
    if spec["mode"] == "after" and spec.get("group_windows"):
        fields["group_windows"] = spec["group_windows"]
    cqp = {"cqp": True} if spec.get("env_cqp_weight") else {}
    if cqp:  # the loss exists in `after`'s code only (main() runs it there alone)
        fields["env_cqp_weight"] = spec["env_cqp_weight"]
    tc = TrainConfig(**fields)
    split = {"val_fraction": VAL_FRACTION, "test_fraction": 0.0, "max_force": 0.0}
    splits, norm, _ = load_splits(spec["dataset"], TrainConfig(**split), which=("train", "val"))
    ws, val_ws = splits["train"], splits["val"]
    torch.manual_seed(spec["seed"])
    model = build_model(tc).to(device)
    opt = make_optimizer(model, tc)
    scales = physical_scales(norm, device)
    step = TrainStep(LossModule(model, tc, scales), model, opt, tc)
    draw = (_before_batches if spec["mode"] == "before" else _after_batches)(ws, tc, device)
    total = spec["warmup"] + spec["steps"]
    windows = encoded = 0
    for i in range(total):
        if i == spec["warmup"]:
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            cpu0, wall0, windows, encoded = (
                time.process_time(),
                time.perf_counter(),
                0,
                0,
            )
        n, batch = next(draw)
        step(batch, lr_at(i, total, tc))
        windows, encoded = windows + n, encoded + n * _encoded_per_window(batch, n)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    cpu_s, wall_s = time.process_time() - cpu0, time.perf_counter() - wall0
    if spec["mode"] == "after":
        from learning.batches import DeviceWindows
    else:
        from learning.train import DeviceWindows
    val = evaluate_losses(model, DeviceWindows(val_ws, device, **cqp), tc, scales)
    return {
        "parameters": sum(p.numel() for p in model.parameters()),
        "horizon": ws.horizon,
        "cloud_points": tc.cloud_points or int(ws.arrays["cloud"].shape[1]),
        "group_windows": getattr(tc, "group_windows", None) if spec["mode"] == "after" else None,
        "train_windows": len(ws),
        "val_windows": len(val_ws),
        "timed_windows": windows,
        "encoded_per_window": encoded / max(windows, 1),
        "cpu_s": cpu_s,
        "wall_s": wall_s,
        "windows_per_cpu_s": windows / cpu_s,
        "windows_per_s": windows / wall_s,
        "cpu_ms_per_window": 1e3 * cpu_s / windows,
        "val_loss": val[SELECT_KEY],
        "val_loss_total": val["loss"],
        "val_after_windows": windows + spec["warmup"] * spec["batch_size"],
        "torch_threads": torch.get_num_threads(),
    }


# ----------------------------------------------------------------------------- parent
def baseline_worktree(ref: str, into: Path) -> Path:
    """A detached `git worktree` of `ref` at `into`: the code a mode times (`before`: the
    baseline commit, `after`: this checkout's HEAD, so uncommitted edits are not timed and
    the checkout may change while the bench runs)."""
    subprocess.run(
        ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(into), ref],
        check=True,
        capture_output=True,
    )
    return into


def mode_code(modes: list[str], baseline_ref: str, tmp: Path) -> dict[str, Path]:
    """The code each mode times: worktrees of the baseline and of HEAD in a git checkout.
    Outside one (a copy of the project on another machine) `after` times the copy itself and
    `before` is skipped, said on the console, as an absent CUDA device is."""
    inside = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], **_QUIET)
    if inside.returncode != 0:
        if "before" in modes:
            print("before: not a git checkout, so no worktree of the baseline; skipped")
        return {"after": ROOT} if "after" in modes else {}
    refs = {"before": baseline_ref, "after": "HEAD"}
    return {m: baseline_worktree(refs[m], tmp / m) for m in modes}


def remove_worktree(path: Path) -> None:
    subprocess.run(
        ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(path)],
        check=False,
        capture_output=True,
    )


def run_child(spec: dict[str, Any], code: Path) -> dict[str, Any]:
    """`child(spec)` in a fresh process with `code` first on sys.path and `threads` OMP
    threads; its figures (the last stdout line, JSON)."""
    env = {
        **os.environ,
        "PYTHONPATH": str(code),
        "OMP_NUM_THREADS": str(spec["threads"]),
    }
    env["MKL_NUM_THREADS"] = str(spec["threads"])
    args = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--child",
        str(code),
        json.dumps(spec),
    ]
    done = subprocess.run(args, env=env, capture_output=True, text=True, cwd=str(code))
    if done.returncode != 0:
        raise RuntimeError(f"child {spec} failed:\n{done.stdout[-2000:]}\n{done.stderr[-4000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def configurations(args: argparse.Namespace) -> list[dict[str, Any]]:
    """Every (device, model, threads, batch) to time, each with its modes."""
    import torch

    out = []
    for device in args.devices.split(","):
        if device.startswith("cuda") and not torch.cuda.is_available():
            print(f"{device}: not available, skipped")
            continue
        threads = [int(t) for t in args.threads.split(",")] if device == "cpu" else [1]
        for model in args.models.split(","):
            for t in threads:
                for batch in [int(b) for b in args.batch_size.split(",")]:
                    steps = args.cuda_steps if device.startswith("cuda") else args.steps
                    out.append(
                        {
                            "device": device,
                            "model": model,
                            "threads": t,
                            "batch_size": batch,
                            "steps": steps,
                            "warmup": args.warmup,
                            "lr": args.lr,
                            "lr_warmup": args.lr_warmup,
                            "group_windows": args.group_windows,
                        }
                    )
    return out


def _median(rows: list[dict[str, Any]], key: str) -> float:
    return statistics.median(r[key] for r in rows)


PER_SEED = (
    "seed",
    "cpu_s",
    "wall_s",
    "windows_per_cpu_s",
    "windows_per_s",
    "cpu_ms_per_window",
    "val_loss",
    "val_loss_total",
)
"""Figures kept for every seed's run; the others are the same in every run of a mode."""


def variants(modes: list[str], weights: list[float]) -> dict[str, tuple[str, float]]:
    """The timed variants, label → (mode, train.env_cqp_weight): every mode without the
    env-CQP loss, and `after` with each weight > 0 (`after+cqp<w>`; the loss is this
    checkout's, so the baseline has no such variant)."""
    out = {m: (m, 0.0) for m in modes} if 0.0 in weights else {}
    if "after" in modes:
        out |= {f"after+cqp{w:g}": ("after", w) for w in weights if w > 0}
    return out


def summarize(
    spec: dict[str, Any],
    runs: dict[str, list[dict[str, Any]]],
    kinds: dict[str, tuple[str, float]],
) -> dict:
    """One configuration's entry per variant (`kinds`: label → mode, env-CQP weight): every
    seed's run, the medians of the rates, the mean validation loss; after ÷ before (rates of
    the medians, losses seed by seed) and, for an env-CQP variant, its median CPU time per
    window ÷ that of its mode without the loss (`vs_env_cqp_0`)."""
    entries = {}
    for label, rows in runs.items():
        med = {k: _median(rows, k) for k in ("windows_per_cpu_s", "windows_per_s")}
        entries[label] = {
            **{k: v for k, v in spec.items() if k != "group_windows"},
            "mode": kinds[label][0],
            "variant": label,
            "env_cqp_weight": kinds[label][1],
            "median_cpu_ms_per_window": _median(rows, "cpu_ms_per_window"),
            **{k: v for k, v in rows[0].items() if k not in PER_SEED},
            **{f"median_{k}": v for k, v in med.items()},
            "val_loss_mean": statistics.mean(r["val_loss"] for r in rows),
            "seeds": [{k: r[k] for k in PER_SEED} for r in rows],
            "projection_hours": {
                "windows": PROJECTION_WINDOWS,
                "dedicated_cores": spec["threads"],
                "hours": PROJECTION_WINDOWS / (med["windows_per_cpu_s"] * spec["threads"]) / 3600,
            },
        }
    if "before" in entries and "after" in entries:
        b, a = entries["before"], entries["after"]
        ratios = [
            x["val_loss"] / y["val_loss"]
            for x, y in zip(runs["after"], runs["before"], strict=True)
        ]
        a["vs_before"] = {
            "windows_per_cpu_s": a["median_windows_per_cpu_s"] / b["median_windows_per_cpu_s"],
            "windows_per_s": a["median_windows_per_s"] / b["median_windows_per_s"],
            "encoded_per_window": a["encoded_per_window"] / b["encoded_per_window"],
            "val_loss_by_seed": ratios,
            "val_loss_mean": a["val_loss_mean"] / b["val_loss_mean"],
        }
    for label, (mode, weight) in kinds.items():
        if weight and mode in entries:
            c, p = entries[label], entries[mode]
            c["vs_env_cqp_0"] = {
                "cpu_ms_per_window": c["median_cpu_ms_per_window"] / p["median_cpu_ms_per_window"],
                "by_seed_cpu_ms_per_window": [
                    x["cpu_ms_per_window"] / y["cpu_ms_per_window"]
                    for x, y in zip(runs[label], runs[mode], strict=True)
                ],
                "val_loss_mean": c["val_loss_mean"] / p["val_loss_mean"],
            }
    return entries


def _print(entry: dict[str, Any]) -> None:
    vs, cqp = entry.get("vs_before"), entry.get("vs_env_cqp_0")
    print(
        f"{entry['model']:9s} {entry['variant']:10s} {entry['device']:4s} threads "
        f"{entry['threads']} batch {entry['batch_size']}: "
        f"{entry['median_cpu_ms_per_window']:.3f} CPU-ms/window, "
        f"{entry['median_windows_per_cpu_s']:8.1f} windows/CPU-s "
        f"({entry['median_windows_per_s']:7.1f}/s wall), {entry['encoded_per_window']:.2f} "
        f"encoded/window, val loss {entry['val_loss_mean']:.4g} (mean of {len(entry['seeds'])} "
        f"seeds) after {entry['val_after_windows']} "
        f"windows; {entry['projection_hours']['hours']:.1f} h for 50 × 262,780"
        + (
            f"  [× {vs['windows_per_cpu_s']:.2f} windows/CPU-s, val × {vs['val_loss_mean']:.4f}]"
            if vs
            else ""
        )
        + (f"  [× {cqp['cpu_ms_per_window']:.2f} CPU-ms/window of no env-CQP loss]" if cqp else "")
    )


def write_results(out: Path, run: dict[str, Any]) -> None:
    """Merge `run` into the result file: entries of another (machine, dataset, model, mode,
    group size, device, threads, batch) stay; runs of the bench before `before`/`after` meant
    grouped encoding stay under `previous`, as they were."""
    doc: dict[str, Any] = {}
    if out.exists():
        try:
            doc = json.loads(out.read_text())
        except json.JSONDecodeError:
            doc = {}
    previous = doc.get("previous", [])
    if doc.get("what", "").startswith("optimizer steps (learning.train.TrainStep)"):
        previous = doc.get("runs", [])  # the file as the per-window bench left it
        runs: list[dict[str, Any]] = []
    else:
        runs = doc.get("runs", [])

    def key(of: dict, r: dict) -> tuple:
        m = of.get("machine", {})
        where = (m.get("host"), m.get("cpu_model"), m.get("gpu"), of.get("dataset"))
        cqp = r.get("env_cqp_weight", 0.0)
        return (*where, r["model"], r["mode"], cqp, r.get("group_windows"), r["device"])

    def full_key(of: dict, r: dict) -> tuple:
        return (*key(of, r), r["threads"], r["batch_size"])

    mine = {full_key(run, r) for r in run["results"]}
    kept = []
    for old in runs:
        old["results"] = [r for r in old.get("results", []) if full_key(old, r) not in mine]
        if old["results"]:
            kept.append(old)
    result = {
        "benchmark": "training",
        "what": "windows/s of optimizer steps of the model and every loss on horizon-4 "
        "windows (batch assembly included), per mode (`modes`); medians over `seeds`; "
        "val_loss: the selection loss (L_pred) on held-out windows after val_after_windows "
        "training windows, each seed's from the same initial weights in every mode; "
        "env_cqp_weight: train.env_cqp_weight (the env-force loss through the CQP; "
        "vs_env_cqp_0: CPU time per window ÷ that of the same mode without it); "
        "projection_hours: "
        "50 × 262,780 windows at the median windows per CPU-second on `dedicated_cores` cores",
        "modes": MODES,
        "runs": [*kept, run],
        "previous": previous,
        "previous_note": "runs of this bench when its modes were before = float32 eager and "
        "after = bf16 autocast (+ torch.compile on CUDA), both encoding every window's "
        "observations (per-window batches)",
    }
    tmp_path = out.with_name(out.name + ".tmp")
    tmp_path.write_text(json.dumps(result, indent=1) + "\n")
    os.replace(tmp_path, out)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", help="a drc dataset (default: a synthetic one, 256 points)")
    p.add_argument("--devices", default="cpu", help="comma list; cuda skipped if absent")
    p.add_argument("--threads", default="1,2", help="comma list of CPU thread counts")
    p.add_argument("--batch-size", default="64", help="comma list of batch sizes")
    p.add_argument("--modes", default="before,after", help=f"comma list of {', '.join(MODES)}")
    p.add_argument("--baseline-ref", default="e7e2747", help="the commit `before` times")
    p.add_argument("--steps", type=int, default=100, help="timed steps per run (CPU)")
    p.add_argument("--cuda-steps", type=int, default=500, help="timed steps per run (CUDA)")
    p.add_argument("--warmup", type=int, default=5, help="untimed steps before the timed ones")
    p.add_argument("--seeds", default=SEEDS, help="comma list: one run of each mode a seed")
    p.add_argument("--lr", type=float, default=0.0, help="peak learning rate; 0 = train.lr")
    p.add_argument("--lr-warmup", type=int, default=5, help="learning-rate warm-up steps")
    p.add_argument("--group-windows", type=int, default=0, help="after: 0 = the default")
    p.add_argument("--models", default="default,cpu-small", help=f"of {', '.join(PRESETS)}")
    p.add_argument(
        "--env-cqp-weight",
        default="0",
        help="comma list of train.env_cqp_weight values; a weight > 0 runs in `after` only",
    )
    p.add_argument("--out", default=str(RESULT))
    p.add_argument(
        "--merge",
        nargs="+",
        metavar="JSON",
        help="only fold the runs of these result files (of runs made side by side with "
        "their own --out) into --out, as each run would have been written",
    )
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    if argv is None and "--child" in sys.argv:
        print(json.dumps(child(json.loads(sys.argv[sys.argv.index("--child") + 2]))))
        return 0
    args = parse_args(argv)
    if args.merge:
        for path in args.merge:
            for run in json.loads(Path(path).read_text())["runs"]:
                write_results(Path(args.out), run)
        print(f"merged {len(args.merge)} file(s) into {args.out}")
        return 0
    from bench._machine import cpu_model
    from learning.runinfo import versions
    from learning.synthetic import write_synthetic_dataset

    modes = args.modes.split(",")
    with tempfile.TemporaryDirectory() as tmp:
        dataset = (
            str(Path(args.dataset).resolve())
            if args.dataset
            else str(
                write_synthetic_dataset(
                    Path(tmp) / "data",
                    episodes=SYNTHETIC_EPISODES,
                    num_steps=SYNTHETIC_STEPS,
                    cloud_points=CLOUD_POINTS,
                )
            )
        )
        code = mode_code(modes, args.baseline_ref, Path(tmp))
        modes = [m for m in modes if m in code]
        kinds = variants(modes, [float(w) for w in args.env_cqp_weight.split(",")])
        try:
            results = []
            for spec in configurations(args):
                repeats: dict[str, list[dict[str, Any]]] = {v: [] for v in kinds}
                for seed in [int(x) for x in args.seeds.split(",")]:
                    for label, (mode, weight) in kinds.items():
                        full = {**spec, "mode": mode, "seed": seed, "dataset": dataset}
                        full["env_cqp_weight"] = weight
                        repeats[label].append({"seed": seed, **run_child(full, code[mode])})
                entries = summarize(spec, repeats, kinds)
                for entry in entries.values():
                    _print(entry)
                results += list(entries.values())
        finally:
            for path in code.values():
                if path != ROOT:
                    remove_worktree(path)
    host = socket.gethostname()
    run = {
        "host": host,
        "machine": {**versions(), "host": host, "cpu_model": cpu_model()},
        "load_average_after": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "timestamp": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "baseline_ref": args.baseline_ref if "before" in modes else None,
        "after_commit": _head(),
        "uncommitted_changes_not_timed": _dirty(),
        "dataset": args.dataset
        or f"synthetic ({SYNTHETIC_EPISODES} episodes × {SYNTHETIC_STEPS} steps, "
        f"{CLOUD_POINTS} points)",
        "command": sys.argv,
        "results": results,
    }
    write_results(Path(args.out), run)
    print(f"wrote {args.out}")
    return 0


def _head() -> str:
    """This checkout's commit (what `after` times)."""
    return subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], **_QUIET
    ).stdout.strip()


def _dirty() -> bool:
    """Whether the checkout has uncommitted changes (which `after` does not time)."""
    out = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain"], **_QUIET).stdout
    return bool(out.strip())


_QUIET: dict[str, Any] = {"capture_output": True, "text": True, "check": False}


if __name__ == "__main__":
    sys.exit(main())
