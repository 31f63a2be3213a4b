"""Checkpoints: one `torch.save` file holding only tensors and plain Python values, so it
loads with `torch.load(weights_only=True)` (no pickled code runs on load).

Keys: format, version, model (state dict), optimizer (state dict), config (resolved run
config, JSON-like), train (the TrainConfig as a dict), normalization (`Normalizer.to_dict`),
step, epoch, next_batch (resume point inside `epoch`), best_val (selection metric),
val_metrics, split (episode indices per split), dataset (root, digest, counts), versions.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

CHECKPOINT_FORMAT = "drc-checkpoint"
CHECKPOINT_VERSION = 1
BEST_NAME = "best.pt"
LAST_NAME = "last.pt"


class CheckpointError(ValueError):
    """A file that is not a usable drc checkpoint; the message says why."""


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write atomically (temporary file + rename); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **payload}, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Safe load (`weights_only=True`); checks the format and version."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist (train first: `drc train`)")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:
        raise CheckpointError(
            f"{path} cannot be loaded safely as a drc checkpoint ({type(err).__name__}: {err})"
        ) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a drc checkpoint")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{path} is checkpoint version {ckpt.get('version')}, this drc reads "
            f"{CHECKPOINT_VERSION}"
        )
    for key, kinds in REQUIRED_KEYS.items():
        if not isinstance(ckpt.get(key), kinds):
            what = "lacks" if key not in ckpt else "has a malformed"
            raise CheckpointError(
                f"{path} {what} `{key}` ({_KIND_NAMES[kinds]} expected): it is not a complete "
                "drc checkpoint (written by `drc train`); use another one or train again"
            )
    check_train_section(ckpt["train"], path)
    return ckpt


def check_train_section(train: dict[str, Any], path: str | Path) -> None:
    """Refuse a checkpoint whose `train` entry does not parse as a TrainConfig, naming the
    field (`train.FIELD`); fields this drc does not know (other versions') are left alone."""
    from learning.config import TrainConfig
    from sims.config import ConfigError, Section, parse_config

    class Stored(Section):
        train: TrainConfig

    known = {k: v for k, v in train.items() if k in TrainConfig.model_fields}
    try:
        parse_config(Stored, {"train": known})
    except ConfigError as err:
        raise CheckpointError(
            f"{path}: its `train` section is not a valid train config: {err}"
        ) from None


REQUIRED_KEYS: dict[str, type | tuple[type, ...]] = {
    "model": dict,
    "optimizer": dict,
    "config": dict,
    "train": dict,
    "normalization": dict,
    "step": int,
    "epoch": int,
    "next_batch": int,
    "best_val": (int, float),
    "split": dict,
    "dataset": dict,
}
"""What a checkpoint must hold (and the types) for evaluation and resumption."""
_KIND_NAMES = {dict: "a dict", int: "an integer", (int, float): "a number"}


def load_model(checkpoint: str | Path, device: str = "cpu") -> tuple[Any, Any, dict[str, Any]]:
    """(model in eval mode, Normalizer, checkpoint dict) from a drc checkpoint."""
    from learning.data import Normalizer
    from learning.model import build_model

    ckpt = load_checkpoint(checkpoint, map_location=device)
    model = build_model(ckpt["train"]).to(device)
    model.load_state_dict(ckpt["model"])
    model.eval()
    return model, Normalizer.from_dict(ckpt["normalization"]), ckpt
