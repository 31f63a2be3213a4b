"""`drc train`: fit the model on a dataset's training episodes, keep the best on validation.

Outputs in `train.out`:
    config.json     the resolved run config (every section, defaults filled in)
    run.json        versions, machine, device, seed, dataset digest, episode split, sizes
    history.json    validation metrics per validation epoch
    best.pt         checkpoint with the lowest validation L_pred (see learning.checkpoint)
    last.pt         checkpoint at the latest validation or interruption (resume from it)
    tb/             TensorBoard: train/* losses and per-head errors, val/*, lr
Each epoch trains on `train.windows_per_epoch` windows (all by default) drawn from every
training episode, in batches grouped by episode whose distinct observations are encoded
once (learning.batches); the draw is seeded by `train.seed`, so a run resumed from `last.pt`
— even one interrupted mid-epoch — follows the same sequence as an uninterrupted one
(bitwise on CPU).

Under `torchrun` the run is data-parallel (learning.distributed): same batches, same
checkpoints and logs (written by rank 0 only), world_size recorded in run.json.
"""

from __future__ import annotations

import json
import math
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from learning import distributed
from learning.batches import DeviceWindows, WindowDraw, group_bounds, group_size
from learning.checkpoint import (
    BEST_NAME,
    LAST_NAME,
    load_checkpoint,
    load_for_resume,
    refuse_earlier_run,
    resume_text,
    save_checkpoint,
)
from learning.config import TrainConfig, resolve_device
from learning.data import (
    NORMALIZED_STD_BAND,
    Normalizer,
    WindowSet,
    load_splits,
    normalization_check,
)
from learning.losses import CQP_PARTS, compute_losses, env_cqp_weight_at, physical_scales
from learning.model import DRCModel, build_model
from learning.runinfo import NullWriter, raise_on_sigterm, summary_writer, versions
from sims.jsonio import write_json

MIN_LR_FRACTION = 0.01
"""The cosine schedule decays to this fraction of `lr`."""
EPOCH_SEED_STRIDE = 100_003
BATCH_SEED_STRIDE = 1_000_003
"""The cloud-point subset of batch b of epoch e (`train.cloud_points`) is drawn by a
generator seeded (seed · EPOCH_SEED_STRIDE + e) · BATCH_SEED_STRIDE + b."""
MODEL_FIELDS = (
    "latent_size",
    "point_widths",
    "vertex_widths",
    "hidden",
    "head_hidden",
    "horizon",
    "contact_height",
)
"""TrainConfig fields a resumed run must share with its checkpoint."""
SPLIT_FIELDS = ("split_seed", "val_fraction", "test_fraction", "max_episodes", "stratify")
"""TrainConfig fields that decide the episode split; a resumed run must keep them, or
episodes it trained on could move into the validation or test set."""
DRAW_FIELDS = ("seed", "batch_size", "windows_per_epoch", "group_windows")
"""TrainConfig fields that decide which windows each step trains on (learning.batches); a
resumed run must keep them to continue the same draw."""
LOG_KEYS = (
    "loss",
    "loss_pred",
    "loss_latent",
    "loss_env_mlp",
    "delta_pos_mm",
    "delta_rot_deg",
    "tool_point_mm",
    "tool_force_n",
    "env_mlp_n",
    *CQP_PARTS,
)
SELECT_KEY = "loss_pred"


def split_config(cfg: Any) -> tuple[TrainConfig, dict[str, Any]]:
    """(TrainConfig, resolved full config as JSON) from a drc Config or a TrainConfig; an
    empty `train.dataset` means the config's `generate.out`."""
    if isinstance(cfg, TrainConfig):
        return cfg, {"train": cfg.model_dump(mode="json")}
    tc: TrainConfig = cfg.train
    if not tc.dataset:
        tc = tc.model_copy(update={"dataset": cfg.generate.out})
    full = cfg.model_dump(mode="json")
    full["train"] = tc.model_dump(mode="json")
    return tc, full


def lr_at(step: int, total: int, tc: TrainConfig) -> float:
    """Learning rate at an optimizer step: linear warm-up, then cosine or constant."""
    warm = min(1.0, (step + 1) / tc.warmup_steps) if tc.warmup_steps else 1.0
    if tc.lr_schedule == "constant":
        return tc.lr * warm
    frac = min(step / max(total, 1), 1.0)
    cos = MIN_LR_FRACTION + (1 - MIN_LR_FRACTION) * 0.5 * (1 + math.cos(math.pi * frac))
    return tc.lr * warm * cos


def make_optimizer(model: torch.nn.Module, tc: TrainConfig) -> torch.optim.Optimizer:
    """AdamW: the fused CUDA kernel on a GPU (one launch for every parameter), the
    multi-tensor (foreach) one on the CPU."""
    on_cuda = next(model.parameters()).device.type == "cuda"
    return torch.optim.AdamW(
        model.parameters(),
        lr=tc.lr,
        weight_decay=tc.weight_decay,
        **({"fused": True} if on_cuda else {"foreach": True}),
    )


class TrainStep:
    """One optimizer step: loss (under bf16 autocast if `train.precision` says so, through
    `torch.compile` if `train.compile`), backward, gradient clipping, AdamW. Returns the
    LOG_KEYS parts as one detached tensor (len(LOG_KEYS),) on the device, so the
    loop synchronizes with the GPU only when it logs."""

    def __init__(self, net: Any, model: DRCModel, opt: torch.optim.Optimizer, tc: TrainConfig):
        self.model, self.opt, self.tc = model, opt, tc
        self.device = next(model.parameters()).device
        self.loss = torch.compile(net) if tc.compile else net
        self.dtype = torch.bfloat16 if tc.precision == "bf16" else None

    def __call__(
        self,
        batch: dict[str, torch.Tensor],
        lr: float,
        weight: float = 1.0,
        env_cqp_weight: float | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        for g in self.opt.param_groups:
            g["lr"] = lr
        with torch.autocast(self.device.type, self.dtype, enabled=self.dtype is not None):
            loss, parts = self.loss(batch, env_cqp_weight)
        self.opt.zero_grad(set_to_none=True)
        (loss * weight if weight != 1.0 else loss).backward()
        if self.tc.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.tc.grad_clip)
        self.opt.step()
        logged = torch.stack([parts[k].detach().double() for k in LOG_KEYS])
        return logged, parts


def evaluate_losses(
    model: DRCModel, data: DeviceWindows, tc: TrainConfig, scales: dict[str, torch.Tensor]
) -> dict[str, float]:
    """Mean of every loss part and per-head error over all windows of `data`, in batches of
    `train.val_batch_size` consecutive windows (grouped: neighbours share observations)."""
    model.eval()
    sums: dict[str, float] = {}
    n = 0
    with torch.no_grad():
        for start in range(0, len(data), tc.val_batch_size):
            rows = np.arange(start, min(start + tc.val_batch_size, len(data)))
            _, parts = compute_losses(model, data.batch(rows), tc, scales)
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + float(v) * len(rows)
            n += len(rows)
    model.train()
    return {k: v / max(n, 1) for k, v in sums.items()}


def history_saved_last(history: list[dict[str, Any]], step: int) -> bool:
    """Whether the latest validation (which writes last.pt) happened at `step`."""
    return bool(history) and history[-1]["step"] == step


def _fmt(parts: dict[str, float]) -> str:
    return (
        f"loss {parts['loss']:.4f} (pred {parts['loss_pred']:.4f} lat "
        f"{parts['loss_latent']:.4f} env {parts['loss_env_mlp']:.4f}) | Δpos "
        f"{parts['delta_pos_mm']:.3f} mm Δrot {parts['delta_rot_deg']:.3f}° tool-pt "
        f"{parts['tool_point_mm']:.2f} mm tool-f {parts['tool_force_n']:.3f} N env-mlp "
        f"{parts['env_mlp_n']:.3f} N"
        + (f" env-cqp {parts['env_cqp_n']:.3f} N" if parts.get("env_cqp_n") else "")
    )


def train(
    cfg: Any,
    resume: str | Path | None = None,
    overwrite: bool = False,
    log: Callable[[str], None] = print,
    verify: bool = True,
) -> Path:
    """Train per `cfg` (a drc Config or a TrainConfig); returns the best checkpoint's path.

    resume: a checkpoint (normally `<out>/last.pt`) to continue from, up to `train.epochs`;
    refused if the model, the episode split or the dataset differ from the checkpoint's.
    overwrite: start afresh even if `train.out` already holds checkpoints.
    verify: check the dataset as every reader does (`sims.store.Dataset`).
    Under torchrun (WORLD_SIZE > 1) every rank calls this; see learning.distributed."""
    tc, full = split_config(cfg)
    device = resolve_device(tc.device)
    dist, device = distributed.setup(device, tc.batch_size)
    try:
        log = log if dist.is_main else _quiet
        return _train(_prepare(tc, full, device, dist, resume, overwrite, log, verify))
    finally:
        distributed.teardown(dist)


def _quiet(msg: str) -> None:
    pass


def _check_same_model(tc: TrainConfig, ckpt: dict[str, Any], what: str = "checkpoint") -> None:
    """Refuse a checkpoint of another model size (MODEL_FIELDS), naming the field."""
    for f in MODEL_FIELDS:
        theirs = ckpt["train"][f]
        mine = list(getattr(tc, f)) if isinstance(getattr(tc, f), tuple) else getattr(tc, f)
        if theirs != mine:
            raise ValueError(f"train.{f} = {mine!r} differs from the {what}'s {theirs!r}")


def _check_resumable(tc: TrainConfig, ckpt: dict[str, Any]) -> None:
    """Refuse to resume a checkpoint of another model size, episode split or window draw."""
    _check_same_model(tc, ckpt)
    for f in SPLIT_FIELDS:
        theirs, mine = ckpt["train"].get(f), getattr(tc, f)
        if theirs is not None and theirs != mine:
            raise ValueError(
                f"train.{f} = {mine!r} differs from the checkpoint's {theirs!r}: resuming "
                "would change the episode split and could move episodes the model trained "
                f"on into the validation or test set; resume with train.{f} = {theirs!r}, "
                "or start a new run (another train.out, or --overwrite)"
            )
    for f in DRAW_FIELDS:  # a checkpoint older than a field trained with its default
        theirs = ckpt["train"].get(f, TrainConfig.model_fields[f].default)
        if theirs != getattr(tc, f):
            raise ValueError(
                f"train.{f} = {getattr(tc, f)!r} differs from the checkpoint's {theirs!r}: "
                "resuming would not continue the run's draw of windows; resume with "
                f"train.{f} = {theirs!r}, or start a new run (another train.out, or --overwrite)"
            )


def _check_same_split(theirs: dict[str, Any], mine: dict[str, list[int]], dataset: str) -> None:
    """Refuse a resume whose episode split differs from the checkpoint's (same fields, but
    a dataset with other episodes)."""
    for name in ("train", "val", "test"):
        a, b = sorted(int(i) for i in theirs.get(name, [])), sorted(mine[name])
        if a != b:
            moved = sorted(set(b) - set(a))
            raise ValueError(
                f"the {name} split of {dataset} is not the checkpoint's ({len(b)} episodes now, "
                f"{len(a)} then; new in it: {moved[:8]}): the dataset's episodes changed since "
                "the checkpoint was written (e.g. more were generated), so resuming would mix "
                "splits; train a new run (another train.out, or --overwrite)"
            )


def _load_data(
    tc: TrainConfig,
    ckpt: dict[str, Any] | None,
    verify: bool,
    log: Callable[[str], None],
    init: dict[str, Any] | None = None,
) -> tuple[dict[str, WindowSet], Normalizer, dict[str, Any]]:
    """The training and validation windows (`load_splits`; a resumed run keeps the
    checkpoint's normalizer and must find its dataset and split, a run initialized from
    `init` keeps that one's normalizer); refuses data that cannot train or validate, and says
    what it filtered."""
    kept = ckpt if ckpt is not None else init
    norm = Normalizer.from_dict(kept["normalization"]) if kept is not None else None
    splits, norm, info = load_splits(
        tc.dataset, tc, norm=norm, which=("train", "val"), verify=verify
    )
    if ckpt is not None:
        if ckpt["dataset"].get("config_digest") != info["config_digest"]:
            raise ValueError(f"dataset {tc.dataset} is not the one the checkpoint was trained on")
        _check_same_split(ckpt["split"], info["split_episodes"], tc.dataset)
    if "train" not in splits or not len(splits["train"]):
        raise ValueError(
            f"dataset {tc.dataset} has no training windows of {tc.horizon + 1} consecutive "
            "in-contact steps; generate more episodes or lower train.horizon"
        )
    if tc.val_fraction > 0 and not len(splits.get("val", ())):
        n_val = len(info["split_episodes"]["val"])
        raise ValueError(
            f"dataset {tc.dataset} leaves the validation split (train.val_fraction = "
            f"{tc.val_fraction}) {n_val} episode(s) and no window of {tc.horizon + 1} "
            f"consecutive in-contact steps ({info['episodes']} ok episodes in all): "
            "generate more episodes (train, validation and test need ≥ 3), or set "
            "train.val_fraction = 0 to train without validation (best.pt is then chosen on "
            "the training loss)"
        )
    if tc.val_fraction == 0:
        log(
            "no validation split (train.val_fraction = 0): best.pt is chosen on each epoch's "
            "mean training loss"
        )
    off = normalization_check(splits["train"])
    if off:
        log(
            f"warning: normalized std over the training windows outside "
            f"{NORMALIZED_STD_BAND}: {', '.join(off)}; the {info['normalization']} "
            "statistics do not describe these windows (outliers?): consider "
            "train.normalization = 'windows' and train.max_force"
        )
    dropped = info["windows_dropped_max_force"]
    if any(dropped.values()):
        log(f"dropped windows with force labels over train.max_force = {tc.max_force} N: {dropped}")
    return splits, norm, info


@dataclass
class _Run:
    """One training run: what `_prepare` builds and `_loop` uses, and the position it
    updates (step, epoch, next batch, best selection loss), which every checkpoint saves
    with the model, the optimizer and the config."""

    tc: TrainConfig
    out: Path
    dist: distributed.DistInfo
    model: DRCModel
    opt: torch.optim.Optimizer
    net: Any
    """The loss module (DDP-wrapped under torchrun), set once the model is restored."""
    scales: dict[str, torch.Tensor]
    train_data: DeviceWindows
    draw: WindowDraw
    """Which training windows each epoch's batches take (learning.batches)."""
    val_data: DeviceWindows | None
    writer: Any
    fixed: dict[str, Any]
    """Checkpoint entries that do not change during the run (config, normalizer, split...)."""
    log: Callable[[str], None]
    history: list[dict[str, Any]] = field(default_factory=list)
    step: int = 0
    epoch: int = 0
    next_batch: int = 0
    best: float = math.inf
    best_step: int = -1

    def restore(self, ckpt: dict[str, Any]) -> None:
        """Continue from checkpoint `ckpt`: model, optimizer, position, best loss, and the
        history up to its step."""
        self.model.load_state_dict(ckpt["model"])
        self.opt.load_state_dict(ckpt["optimizer"])
        self.step, self.epoch, self.next_batch = ckpt["step"], ckpt["epoch"], ckpt["next_batch"]
        self.best = ckpt["best_val"]
        self.best_step = ckpt.get("best_step", -1)
        if (self.out / "history.json").exists():
            old = json.loads((self.out / "history.json").read_text())
            self.history = [h for h in old if h["step"] <= self.step]

    def save(self, name: str, val_metrics: dict[str, float] | None, best: bool = False) -> None:
        """Checkpoint `name` in train.out (rank 0 only); `best`: best.pt too, in one step
        with it (see learning.checkpoint)."""
        if self.dist.is_main:
            self.best_step = self.step if best else self.best_step
            save_checkpoint(
                self.out / name,
                {
                    "model": self.model.state_dict(),
                    "optimizer": self.opt.state_dict(),
                    **self.fixed,
                    "step": self.step,
                    "epoch": self.epoch,
                    "next_batch": self.next_batch,
                    "best_val": self.best,
                    "best_step": self.best_step,
                    "val_metrics": val_metrics or {},
                },
                also=self.out / BEST_NAME if best else None,
            )


def _train(run: _Run) -> Path:
    """Loop over a prepared run; Ctrl-C or SIGTERM saves last.pt to resume from. Returns
    best.pt (last.pt when no epoch was validated)."""
    previous_term = raise_on_sigterm()
    try:
        _loop(run)
    except KeyboardInterrupt:
        run.save(LAST_NAME, None)  # no barrier: the other ranks may be gone
        run.log(
            f"interrupted at epoch {run.epoch + 1} batch {run.next_batch} (step {run.step}); "
            f"resume with --resume {run.out / LAST_NAME}"
        )
        raise
    finally:
        run.writer.close()
        if previous_term is not None:
            signal.signal(signal.SIGTERM, previous_term)
    best_path = run.out / BEST_NAME
    return best_path if best_path.exists() else run.out / LAST_NAME


def _load_resumed(
    resume: str | Path | None,
    tc: TrainConfig,
    device: torch.device,
    out: Path,
    log: Callable[[str], None],
    dist: distributed.DistInfo,
) -> dict[str, Any] | None:
    """The checkpoint to resume from (None for a new run), checked against `tc`."""
    if not resume:
        return None
    ckpt = load_for_resume(resume, out, device, log, dist.is_main)
    _check_resumable(tc, ckpt)
    return ckpt


def _load_init(tc: TrainConfig, device: torch.device) -> dict[str, Any] | None:
    """The checkpoint `train.init_from` names (None if empty), checked to be of this model."""
    if not tc.init_from:
        return None
    init = load_checkpoint(tc.init_from, device)
    _check_same_model(tc, init, f"train.init_from checkpoint {tc.init_from}")
    return init


def window_draw(ws: WindowSet, tc: TrainConfig, log: Callable[[str], None]) -> WindowDraw:
    """The draw of training windows (learning.batches) `tc` asks for over `ws`; says when
    train.windows_per_epoch exceeds the windows there are (an epoch is then every window)."""
    bounds = group_bounds(ws, group_size(tc.group_windows, tc.batch_size))
    draw = WindowDraw(bounds, tc.seed, tc.batch_size, tc.windows_per_epoch)
    if tc.windows_per_epoch and tc.windows_per_epoch > len(ws):
        log(
            f"train.windows_per_epoch = {tc.windows_per_epoch} exceeds the {len(ws)} training "
            "windows: each epoch trains on every window once"
        )
    return draw


def _prepare(
    tc: TrainConfig,
    full: dict[str, Any],
    device: torch.device,
    dist: distributed.DistInfo,
    resume: str | Path | None,
    overwrite: bool,
    log: Callable[[str], None],
    verify: bool,
) -> _Run:
    """The output directory, the checkpoint to resume (checked), the data, the model and
    optimizer (restored on resume), config.json, run.json and the TensorBoard writer."""
    out = Path(tc.out)
    if not resume and not overwrite:
        refuse_earlier_run(out)
    dist.barrier()  # no rank may see files rank 0 writes below before its own check
    if dist.is_main:
        out.mkdir(parents=True, exist_ok=True)
    if tc.threads:
        torch.set_num_threads(tc.threads)
    ckpt = _load_resumed(resume, tc, device, out, log, dist)
    init = _load_init(tc, device) if ckpt is None else None
    splits, norm, data_info = _load_data(tc, ckpt, verify, log, init)
    cqp = tc.env_cqp_weight > 0
    val = DeviceWindows(splits["val"], device, cqp) if len(splits.get("val", ())) else None

    torch.manual_seed(tc.seed)
    model = build_model(tc).to(device)
    opt = make_optimizer(model, tc)
    scales = physical_scales(norm, device)
    fixed = {
        "config": full,
        "train": tc.model_dump(mode="json"),
        "normalization": norm.to_dict(),
        "split": data_info["split_episodes"],
        "dataset": {k: v for k, v in data_info.items() if k != "split_episodes"},
        "versions": versions(),
    }
    run = _Run(
        tc=tc,
        out=out,
        dist=dist,
        model=model,
        opt=opt,
        net=None,
        scales=scales,
        train_data=DeviceWindows(splits["train"], device, cqp),
        draw=window_draw(splits["train"], tc, log),
        val_data=val,
        writer=NullWriter(),
        fixed=fixed,
        log=log,
    )
    if ckpt is not None:
        run.restore(ckpt)
        log(resume_text(resume, ckpt, tc.epochs))
    elif init is not None:
        model.load_state_dict(init["model"])
        log(
            f"initialized from {tc.init_from} (step {init['step']}, epoch {init['epoch']}, "
            f"trained on {init['dataset'].get('dataset', '?')}): its weights and normalizer; "
            "a fresh optimizer and schedule"
        )
    run.net = distributed.wrap(model, tc, scales, dist)  # after a restore: DDP broadcasts it
    n_params = sum(p.numel() for p in model.parameters())
    if dist.is_main:
        _start_files(run, full, device, data_info, n_params, resume)
    log(
        f"train: {len(run.train_data)} windows ({len(splits['train'].episodes['index'])} "
        f"episodes), val: {f'{len(val)} windows' if val else 'none'}; {n_params} parameters "
        f"on {device}; {run.draw.batches} steps/epoch ({run.draw.per_epoch} windows) × "
        f"{tc.epochs} epochs" + (f"; DDP over {dist.world_size} processes" if dist.enabled else "")
    )
    return run


def _start_files(
    run: _Run,
    full: dict[str, Any],
    device: torch.device,
    data_info: dict[str, Any],
    n_params: int,
    resume: str | Path | None,
) -> None:
    """config.json, run.json and the TensorBoard writer of a (resumed) run (rank 0)."""
    write_json(run.out / "config.json", full)
    info = {
        "seed": run.tc.seed,
        "device": str(device),
        "versions": run.fixed["versions"],
        "dataset": data_info,
        "parameters": n_params,
        "command": sys.argv,
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "resumed_from": str(resume) if resume else None,
        "initialized_from": run.tc.init_from or None,
        "world_size": run.dist.world_size,
    }
    write_json(run.out / "run.json", info)
    run.writer = summary_writer(run.out / "tb", run.step if resume else None, run.log)


def _loop(run: _Run) -> None:
    """The training loop: per epoch its drawn windows, per batch one optimizer step; a
    console line and TensorBoard points every `log_every` steps; at the end of every
    `val_every`-th epoch (and the last) validation, best.pt and last.pt; a stop at
    `max_steps`. Every rank runs it; rank 0 alone validates and writes. A resumed run enters
    at (epoch, next_batch) and continues the same draw."""
    tc, draw = run.tc, run.draw
    total_steps = draw.batches * tc.epochs
    step = TrainStep(run.net, run.model, run.opt, tc)
    meter = _Meter(run.train_data.device)
    run.model.train()
    stopped = False
    while run.epoch < tc.epochs and not stopped:
        rows = draw.epoch_rows(run.epoch)
        meter.start_epoch()
        for b in range(run.next_batch, draw.batches):
            batch_rows = draw.batch_rows(rows, b)
            lr = lr_at(run.step, total_steps, tc)
            meter.add(_optimizer_step(run, step, batch_rows, b, lr), len(batch_rows))
            run.step, run.next_batch = run.step + 1, b + 1
            if run.step % tc.log_every == 0:
                _log_train(run, meter.take_running(), lr)
            stopped = bool(tc.max_steps and run.step >= tc.max_steps)
            if stopped:
                break
        if run.next_batch == draw.batches:  # the epoch is done
            run.epoch, run.next_batch = run.epoch + 1, 0
            if run.epoch % tc.val_every == 0 or run.epoch == tc.epochs:
                _end_of_epoch(run, meter.epoch_means())
    if stopped or not history_saved_last(run.history, run.step):
        run.save(LAST_NAME, None)
    run.dist.barrier()
    if stopped:
        run.log(
            f"stopped at train.max_steps = {tc.max_steps} (step {run.step}); "
            f"resume with --resume {run.out / LAST_NAME}"
        )


def _optimizer_step(
    run: _Run, step: TrainStep, rows: np.ndarray, b: int, lr: float
) -> torch.Tensor:
    """One optimizer step on batch `b` (window rows `rows`) of the current epoch; under DDP
    on this rank's shard. Returns the step's LOG_KEYS (len(LOG_KEYS),) float64, global-batch
    means, on the training device."""
    tc, dist = run.tc, run.dist
    cloud_seed = (tc.seed * EPOCH_SEED_STRIDE + run.epoch) * BATCH_SEED_STRIDE + b
    mine, weight = distributed.shard(rows, dist)
    batch = run.train_data.batch(mine, tc.cloud_points, torch.Generator().manual_seed(cloud_seed))
    logged, parts = step(batch, lr, weight, env_cqp_weight_at(run.step, tc))
    if dist.enabled:
        reduced = distributed.reduce_parts(parts, LOG_KEYS, weight, dist)
        logged = torch.tensor([reduced[k] for k in LOG_KEYS], dtype=torch.float64)
    return logged.to(run.train_data.device, torch.float64)


class _Meter:
    """Sums of the logged losses (LOG_KEYS) over the steps since the last log line (plain
    means) and over the epoch's windows (window-weighted), kept on the device so the GPU
    syncs only when a log line or an epoch's end reads them."""

    def __init__(self, device: torch.device):
        self.zeros = torch.zeros(len(LOG_KEYS), dtype=torch.float64, device=device)
        self.running, self.steps = self.zeros.clone(), 0
        self.windows_since = 0
        self.since = time.perf_counter()
        self.start_epoch()

    def start_epoch(self) -> None:
        self.epoch_sum, self.epoch_windows = self.zeros.clone(), 0

    def add(self, logged: torch.Tensor, windows: int) -> None:
        self.running += logged
        self.epoch_sum += logged * windows
        self.steps, self.epoch_windows = self.steps + 1, self.epoch_windows + windows
        self.windows_since += windows

    def take_running(self) -> tuple[dict[str, float], float]:
        """(mean of each LOG_KEYS over the steps since the last call, windows/s since)."""
        mean = dict(zip(LOG_KEYS, (self.running / self.steps).tolist(), strict=True))
        now = time.perf_counter()  # after .tolist(): the GPU has caught up
        rate = self.windows_since / max(now - self.since, 1e-9)
        self.running, self.steps, self.windows_since, self.since = self.zeros.clone(), 0, 0, now
        return mean, rate

    def epoch_means(self) -> dict[str, float]:
        """Window-weighted mean of each LOG_KEYS over the epoch's steps (since a resume)."""
        sums = self.epoch_sum.tolist()
        return {k: v / max(self.epoch_windows, 1) for k, v in zip(LOG_KEYS, sums, strict=True)}


def _log_train(run: _Run, running: tuple[dict[str, float], float], lr: float) -> None:
    """A console line and TensorBoard points of the steps since the last one."""
    mean, rate = running
    for k, v in {**{f"train/{k}": v for k, v in mean.items()}, "lr": lr}.items():
        run.writer.add_scalar(k, v, run.step)
    run.writer.add_scalar("train/windows_per_s", rate, run.step)
    run.log(
        f"epoch {run.epoch + 1}/{run.tc.epochs} step {run.step} | {_fmt(mean)} | lr "
        f"{lr:.2e} | {rate:.0f} win/s"
    )


def _end_of_epoch(run: _Run, train_means: dict[str, float]) -> None:
    """Validation of the epoch just finished (on the epoch's training batches when there is
    no validation split) and its checkpoints, by rank 0; the other ranks wait for it."""
    if run.dist.is_main:
        if run.val_data is not None:
            val = evaluate_losses(run.model, run.val_data, run.tc, run.scales)
        else:
            val = train_means
        _validated(run, val)
    run.dist.barrier()


def _validated(run: _Run, val: dict[str, float]) -> None:
    """Record the selection losses `val` of the epoch just finished (on the validation
    windows, or the epoch's training batches when there are none) in TensorBoard,
    history.json and the console; save best.pt when they beat the best so far, and last.pt.
    A non-finite loss stops the run."""
    on_val, epoch, step = run.val_data is not None, run.epoch, run.step
    if not math.isfinite(val[SELECT_KEY]):
        raise ValueError(
            f"{'validation' if on_val else 'training'} loss is {val[SELECT_KEY]} at epoch "
            f"{epoch} (step {step}): the model diverged (lower train.lr) or the data holds "
            f"non-finite values (check it with `drc inspect {run.tc.dataset}`); no best.pt "
            "written from it"
        )
    tag = "val" if on_val else "train_epoch"
    for k in LOG_KEYS:
        run.writer.add_scalar(f"{tag}/{k}", val[k], step)
    improved = val[SELECT_KEY] < run.best
    run.best = min(run.best, val[SELECT_KEY])
    run.history.append(
        {"epoch": epoch, "step": step, **val, "best": improved, "on": "val" if on_val else "train"}
    )
    write_json(run.out / "history.json", run.history)
    label = "val" if on_val else "training loss of"
    run.log(f"{label} epoch {epoch}: {_fmt(val)}{'  [best]' if improved else ''}")
    run.save(LAST_NAME, val, best=improved)
