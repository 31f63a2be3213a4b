"""Data-parallel training under `torchrun` (DistributedDataParallel).

`drc train` started by `torchrun --nproc_per_node N` sees WORLD_SIZE/RANK/LOCAL_RANK and
trains with N processes: nccl with one GPU each (cuda:LOCAL_RANK) on CUDA, gloo on CPU.
Every optimizer step takes ONE global batch of `train.batch_size` windows, drawn exactly as
a single process draws it; rank r processes the r-th contiguous shard of it. Each shard's
loss (a mean over its windows) is weighted by shard size × world size / batch size, so the
gradient DDP averages over ranks is the single-process gradient of the whole global batch
(weight 1 for equal shards; the weights also cover a smaller last batch of an epoch).
Only rank 0 validates and writes logs, TensorBoard, JSON files and checkpoints.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn


@dataclass(frozen=True)
class DistInfo:
    """This process's place in the run; world_size 1 = a plain single-process run."""

    world_size: int = 1
    rank: int = 0
    local_rank: int = 0
    initialized_here: bool = False

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.enabled:
            torch.distributed.barrier()


def env_world() -> tuple[int, int, int]:
    """(world_size, rank, local_rank) from the torchrun environment; (1, 0, 0) without it."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", str(rank)))
    return world, rank, local


def setup(device: torch.device, batch_size: int) -> tuple[DistInfo, torch.device]:
    """Join the torchrun process group (if WORLD_SIZE > 1) and pick this rank's device:
    cuda:LOCAL_RANK with nccl when `device` is CUDA, else CPU with gloo."""
    world, rank, local = env_world()
    if world <= 1:
        return DistInfo(), device
    if batch_size % world:
        raise ValueError(
            f"train.batch_size = {batch_size} must be divisible by the world size {world} "
            "(each of the torchrun processes takes an equal shard of every batch)"
        )
    if device.type == "cuda":
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
        backend = "nccl"
    else:
        backend = "gloo"
    dist = torch.distributed
    here = not dist.is_initialized()
    if here:
        dist.init_process_group(backend, rank=rank, world_size=world)
    return DistInfo(world, rank, local, here), device


def teardown(info: DistInfo) -> None:
    """Leave the process group if `setup` created it."""
    if info.initialized_here and torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


def shard(rows: Any, info: DistInfo) -> tuple[Any, float]:
    """This rank's contiguous shard of a global batch's window rows (a numpy array or a
    tensor, (R,)) and its loss weight (shard size × world size / batch size); shard sizes
    as `numpy.array_split`'s. Contiguous, so the windows of one episode group mostly stay on
    one rank and share their encoded observations. A rank whose shard is empty (a last
    batch smaller than the world) gets one window with weight 0, so it still joins the
    all-reduce."""
    if not info.enabled:
        return rows, 1.0
    n, world = len(rows), info.world_size
    lo = info.rank * (n // world) + min(info.rank, n % world)
    part = rows[lo : lo + n // world + (info.rank < n % world)]
    if not len(part):
        return rows[:1], 0.0
    return part, len(part) * world / n


def reduce_parts(
    parts: dict[str, torch.Tensor], keys: tuple[str, ...], weight: float, info: DistInfo
) -> dict[str, float]:
    """Batch means of `keys` over the global batch from each rank's shard means (weighted
    all-reduce); per-vertex means (env_mlp_n) become window-weighted means."""
    if not info.enabled:
        return {k: float(parts[k]) for k in keys}
    vec = torch.stack([parts[k].detach().float() for k in keys]).cpu() * weight
    if torch.distributed.get_backend() == "nccl":
        vec = vec.cuda()
    torch.distributed.all_reduce(vec)
    vec = (vec / info.world_size).cpu()
    return {k: float(v) for k, v in zip(keys, vec, strict=True)}


class LossModule(nn.Module):
    """`compute_losses` as a module's forward, so DDP sees the forward pass (the model's
    encode/rollout/heads bypass its own forward) and can all-reduce the gradients."""

    def __init__(self, model: nn.Module, cfg: Any, scales: dict[str, torch.Tensor]):
        super().__init__()
        self.model = model
        self.cfg = cfg
        self.scales = scales

    def forward(
        self, batch: dict[str, torch.Tensor], env_cqp_weight: float | None = None
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        from learning.losses import compute_losses

        return compute_losses(self.model, batch, self.cfg, self.scales, env_cqp_weight)


def wrap(model: nn.Module, cfg: Any, scales: dict[str, torch.Tensor], info: DistInfo) -> Any:
    """A callable batch → (loss, parts): DDP over `LossModule` when distributed, else the
    plain loss. Parameters are those of `model` (DDP broadcasts rank 0's at wrap time)."""
    loss = LossModule(model, cfg, scales)
    if not info.enabled:
        return loss
    dev = next(model.parameters()).device
    ids = [dev.index] if dev.type == "cuda" else None
    return nn.parallel.DistributedDataParallel(loss, device_ids=ids)
