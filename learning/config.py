"""Configuration of training (`[train]`) and evaluation (`[evaluate]`); no torch import.

Defaults follow the paper (Sec. IV-A, V-B): horizon T = 4, loss weights α = β = 1,
γ = 0.1, ζ = 1e-3, 50 epochs with the best-on-validation model kept, and the relaxed
CQP with ρ = 1e-3. Sizes the paper does not give (widths, latent size, batch, lr) are
ours and are recorded in every run's resolved config.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Literal

from pydantic import Field, field_validator, model_validator

from sims.config import OutDir, Section

if TYPE_CHECKING:
    import torch

DEVICE_PATTERN = r"^(auto|cpu|cuda(:\d+)?)$"
Device = Annotated[str, Field(pattern=DEVICE_PATTERN, description="auto | cpu | cuda[:k]")]
"""A torch device field (auto: CUDA when there is one, else the CPU; `resolve_device`)."""
Rho = Annotated[float, Field(gt=0.0, le=1.0, description="relaxed-CQP env-force weight ρ")]
"""The relaxed CQP's weight ρ on the env forces (paper: 1e-3)."""
PredictedContactHeight = Annotated[
    float,
    Field(
        ge=0.0,
        le=0.05,
        description="m; ground-contact tolerance for predicted poses; 0 = the checkpoint's",
    ),
]
"""Which vertices of a predicted block pose touch the ground (CQP contacts, MLP masking)."""


def resolve_device(name: str) -> torch.device:
    """A `Device` field's torch device: `auto` → CUDA when available, else CPU; refuses CUDA
    when there is none. (Imports torch when called, not when this module is imported.)"""
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} asked for, but torch sees no CUDA device")
    return torch.device(name)


class TrainConfig(Section):
    """`drc train`: data, model size, losses, optimizer, logging."""

    dataset: str = Field("", description="dataset directory; empty: generate.out")
    out: OutDir = Field("runs/quickstart/train", description="output directory of the run")
    seed: int = Field(0, ge=0, le=2**31 - 1, description="model init and batch order")
    split_seed: int = Field(0, ge=0, le=2**31 - 1, description="episode split permutation")
    val_fraction: float = Field(0.1, ge=0.0, lt=1.0, description="episodes for validation")
    test_fraction: float = Field(0.1, ge=0.0, lt=1.0, description="episodes held out for test")
    max_episodes: int = Field(0, ge=0, description="use only the first N ok episodes; 0 = all")
    stratify: bool = Field(
        False,
        description="split each (shape, primitive) class on its own, so every split holds "
        "the classes as the dataset does (the paper's 500 push + 500 pivot test episodes per "
        "class); false: one permutation of all episodes",
    )
    horizon: int = Field(4, ge=1, le=40, description="T, transitions per training window")
    epochs: int = Field(50, ge=1, le=100_000)
    windows_per_epoch: int | None = Field(
        None,
        ge=1,
        le=10**9,
        description="windows an epoch draws from all training episodes, walking through "
        "seeded passes over every window (learning.batches); None = every window once; more "
        "than the training split holds = every window once",
    )
    batch_size: int = Field(64, ge=1, le=65536, description="windows per optimizer step")
    group_windows: int = Field(
        1,
        ge=1,
        le=65536,
        description="most consecutive windows of one episode drawn together into a batch: "
        "they share observations, encoded once (fewer encoder passes), but train less per "
        "window than windows drawn one by one; at most half of batch_size is used; 1 = "
        "windows drawn one by one",
    )
    val_batch_size: int = Field(512, ge=1, le=65536, description="windows per validation pass")
    lr: float = Field(1e-3, gt=0.0, le=1.0, description="peak Adam learning rate")
    lr_schedule: Literal["cosine", "constant"] = "cosine"
    warmup_steps: int = Field(100, ge=0, description="linear learning-rate warm-up")
    weight_decay: float = Field(0.0, ge=0.0, le=1.0, description="AdamW decoupled decay")
    grad_clip: float = Field(1.0, ge=0.0, description="max global grad norm; 0 = off")
    latent_size: int = Field(64, ge=2, le=4096, description="size of the latent l")
    point_widths: tuple[int, ...] = Field((64, 128, 256), description="tool-cloud PointNet")
    vertex_widths: tuple[int, ...] = Field((64, 128), description="block-vertex PointNet")
    hidden: int = Field(256, ge=4, le=8192, description="width of the fusion/dynamics MLPs")
    head_hidden: int = Field(128, ge=4, le=8192, description="width of the output heads")
    cloud_points: int = Field(0, ge=0, description="random subset of the cloud per step; 0 = all")
    alpha: float = Field(1.0, ge=0.0, description="tool-point loss weight α")
    beta: float = Field(1.0, ge=0.0, description="tool-force loss weight β")
    gamma: float = Field(0.1, ge=0.0, description="latent-consistency weight γ")
    zeta: float = Field(1e-3, ge=0.0, description="latent-norm weight ζ")
    env_mlp_weight: float = Field(1.0, ge=0.0, description="MLP env-force baseline head loss")
    env_mlp_detach: bool = Field(
        True, description="baseline head sees a detached latent (leaves the main model as is)"
    )
    env_cqp_weight: float = Field(
        0.0,
        ge=0.0,
        description="weight of the env-force loss through the Contact QP on the predicted "
        "tool point and force (learning.losses.env_cqp_loss); 0 = the paper's training",
    )
    init_from: str = Field(
        "",
        description="a checkpoint whose model weights start this run (fine-tuning, e.g. with "
        "env_cqp_weight): the same model fields, its normalizer kept (the weights work in its "
        "units); the optimizer, step and schedule start afresh. Empty: random weights",
    )
    env_cqp_warmup_steps: int = Field(
        0, ge=0, description="optimizer steps over which env_cqp_weight ramps up from 0"
    )
    latent_target_grad: bool = Field(
        False, description="let the consistency loss back-propagate into the encoded targets"
    )
    contact_height: float = Field(
        2e-3, gt=0.0, le=0.05, description="m; a vertex this close to the ground is in contact"
    )
    max_force: float = Field(
        20.0,
        ge=0.0,
        description="N; windows with a larger tool/ground force label are "
        "dropped as simulator failures (train and evaluation); 0 = keep all",
    )
    normalization: Literal["dataset", "windows"] = Field(
        "dataset",
        description="statistics over every in-contact step of the dataset, or over the "
        "training windows only (after the max_force filter)",
    )
    device: Device = "auto"
    threads: int = Field(0, ge=0, le=1024, description="torch CPU threads; 0 = torch default")
    precision: Literal["fp32", "bf16"] = Field(
        "fp32",
        description="bf16: the forward pass and losses under bfloat16 autocast (weights, "
        "optimizer and gradients stay float32); for GPUs with bf16 tensor cores",
    )
    compile: bool = Field(
        False,
        description="torch.compile the loss (model + losses) once per run; the first steps "
        "pay the compilation",
    )
    log_every: int = Field(50, ge=1, description="optimizer steps per console line/TB point")
    val_every: int = Field(1, ge=1, description="epochs between validations (and checkpoints)")
    max_steps: int = Field(0, ge=0, description="stop after this many optimizer steps; 0 = off")

    @field_validator("normalization", mode="before")
    @classmethod
    def _older_name(cls, value: object) -> object:
        """Configs and checkpoints written before the statistics left the dataset manifest
        call "dataset" normalization "manifest"."""
        return "dataset" if value == "manifest" else value

    @model_validator(mode="after")
    def _fractions(self) -> TrainConfig:
        if self.val_fraction + self.test_fraction >= 1.0:
            raise ValueError(
                "train.val_fraction + train.test_fraction must be < 1 (some episodes must train)"
            )
        if not self.point_widths or not self.vertex_widths:
            raise ValueError("train.point_widths and train.vertex_widths must not be empty")
        return self


class EvaluateConfig(Section):
    """`drc evaluate`: which model, which data, the CQP, where the report goes."""

    checkpoint: str = Field("", description="checkpoint file; empty: <train.out>/best.pt")
    dataset: str = Field("", description="dataset directory; empty: the training dataset")
    out: str = Field("", description="report directory; empty: <checkpoint dir>/eval")
    split: Literal["auto", "test", "val", "train", "all"] = Field(
        "auto", description="auto: the held-out test split on the training dataset, else all"
    )
    horizon: int = Field(0, ge=0, le=40, description="steps to roll out; 0 = train.horizon")
    rho: Rho = 1e-3
    contact_height: PredictedContactHeight = 0.0
    batch_size: int = Field(512, ge=1, le=1_000_000, description="windows per forward pass")
    device: Device = "cpu"
    max_windows: int = Field(0, ge=0, description="evaluate at most N windows; 0 = all")
