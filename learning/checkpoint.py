"""Checkpoints: one file per checkpoint, `drc-checkpoint 2 sha256=<hex> bytes=<n>` on its
first line and then a `torch.save` archive holding only tensors and plain Python values, so
it loads with `torch.load(weights_only=True)` (no pickled code runs on load). The SHA-256 of
the archive is checked before torch parses any of it: a checkpoint damaged on disk is
refused, never evaluated. Files of format 1 (the bare archive, no checksum) still load,
with a word that they cannot be verified.

Keys: format, version, model (state dict), optimizer (state dict), config (resolved run
config, JSON-like), train (the TrainConfig as a dict), normalization (`Normalizer.to_dict`),
step, epoch, next_batch (resume point inside `epoch`), best_val (selection metric),
best_step (the step best.pt was saved at), val_metrics, split (episode indices per split),
dataset (root, digest, counts), versions.

A run's directory holds last.pt and best.pt. Both are written atomically (temporary file,
fsync, rename) and together, last.pt first, with Ctrl-C and SIGTERM held back until both
are done; a resume from a last.pt saved at its own best step rewrites a best.pt left older
by a harder stop (`kill -9`, power loss) between the two renames.
"""

from __future__ import annotations

import hashlib
import io
import os
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from sims.diskio import UnsafeFile, open_regular, write_bytes
from sims.signals import signals_deferred

CHECKPOINT_FORMAT = "drc-checkpoint"
CHECKPOINT_VERSION = 1
"""Version of the payload (its keys); the file format is FILE_VERSION."""
FILE_VERSION = 2
"""2: a header line with the SHA-256 of the archive that follows; 1: the bare archive."""
BEST_NAME = "best.pt"
LAST_NAME = "last.pt"
RUN_FILES = (LAST_NAME, BEST_NAME, "history.json")
"""Files of a training run that a fresh run into the same directory would replace."""
MAX_CHECKPOINT_BYTES = 16 << 30
"""Largest checkpoint read (B); drc's models are a few MB."""
HEADER_BYTES = 128
"""Most bytes of a checkpoint's first line."""
_HEADER = re.compile(rb"drc-checkpoint (\d+) sha256=([0-9a-f]{64}) bytes=(\d+)\n")
_ZIP_MAGIC = b"PK\x03\x04"


class CheckpointError(ValueError):
    """A file that is not a usable drc checkpoint; the message says why."""


def checkpoint_bytes(payload: dict[str, Any]) -> bytes:
    """The file content of a checkpoint of `payload`: header line, then the archive."""
    buf = io.BytesIO()
    torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **payload}, buf)
    body = buf.getvalue()
    digest = hashlib.sha256(body).hexdigest()
    return f"drc-checkpoint {FILE_VERSION} sha256={digest} bytes={len(body)}\n".encode() + body


def save_checkpoint(
    path: str | Path, payload: dict[str, Any], also: str | Path | None = None
) -> Path:
    """Write checkpoint `path` atomically with its checksum; returns the path. `also`: a
    second file with the same content (best.pt beside last.pt), written after `path`, the
    pair with Ctrl-C and SIGTERM held back until both are on disk. A full disk raises
    `sims.diskio.WriteFailed` naming the file and the bytes needed, the old file kept."""
    path = Path(path)
    data = checkpoint_bytes(payload)
    with signals_deferred():
        write_bytes(path, data)
        if also is not None:
            write_bytes(also, data)
    return path


def _read_archive(path: Path, log: Callable[[str], None]) -> bytes:
    """The verified torch archive of checkpoint file `path` (a regular file)."""
    try:
        fd, st = open_regular(path, what="checkpoint")
    except UnsafeFile as err:
        raise CheckpointError(str(err)) from None
    try:
        if st.st_size > MAX_CHECKPOINT_BYTES:
            raise CheckpointError(f"checkpoint {path} is {st.st_size} bytes: not a drc checkpoint")
        with open(fd, "rb", closefd=False) as f:
            first = f.read(HEADER_BYTES)
            if first.startswith(_ZIP_MAGIC):  # format 1: no checksum to check
                log(
                    f"note: {path} is a checkpoint of file format 1, written before "
                    "checkpoints carried a checksum: it is loaded unverified"
                )
                f.seek(0)
                return f.read()
            m = _HEADER.match(first)
            if not m or int(m.group(1)) != FILE_VERSION:
                raise CheckpointError(f"{path} is not a drc checkpoint (no drc header)")
            size = int(m.group(3))
            if st.st_size != m.end() + size:
                raise CheckpointError(
                    f"checkpoint {path} holds {st.st_size - m.end()} bytes after its header, "
                    f"which says {size}: truncated or damaged; use another checkpoint "
                    "(last.pt or best.pt) or train again"
                )
            f.seek(m.end())
            body = f.read(size)
    finally:
        os.close(fd)
    if hashlib.sha256(body).hexdigest() != m.group(2).decode():
        raise CheckpointError(
            f"checkpoint {path} does not match its checksum: it changed since it was written "
            "(damaged on disk or edited); use another checkpoint (last.pt or best.pt) or "
            "train again"
        )
    return body


def _note(msg: str) -> None:
    print(msg, file=sys.stderr)


def load_checkpoint(
    path: str | Path,
    map_location: str | torch.device = "cpu",
    log: Callable[[str], None] = _note,
) -> dict[str, Any]:
    """Safe load: a regular file whose checksum matches (before torch parses it), then
    `weights_only=True`; checks the format, version and the keys a run needs."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist (train first: `drc train`)")
    body = _read_archive(path, log)
    try:
        ckpt = torch.load(io.BytesIO(body), map_location=map_location, weights_only=True)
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
        value = ckpt.get(key)
        if not isinstance(value, kinds) or isinstance(value, bool):
            what = "lacks" if key not in ckpt else "has a malformed"
            raise CheckpointError(
                f"{path} {what} `{key}` ({_KIND_NAMES[kinds]} expected): it is not a complete "
                "drc checkpoint (written by `drc train`); use another one or train again"
            )
    check_train_section(ckpt["train"], path)
    return ckpt


def load_for_resume(
    path: str | Path,
    out: str | Path,
    map_location: str | torch.device = "cpu",
    log: Callable[[str], None] = _note,
    repair: bool = True,
) -> dict[str, Any]:
    """`load_checkpoint(path)` for resuming a run in directory `out`; with `repair` (the one
    process that writes the run's files), a best.pt there left older than the best step
    `path` records (a stop between the two renames) is rewritten from `path` when that is
    the best step's checkpoint."""
    ckpt = load_checkpoint(path, map_location, log)
    best_step = ckpt.get("best_step")
    if not repair or best_step is None or best_step != ckpt["step"]:
        return ckpt
    best = Path(out) / BEST_NAME
    try:
        stale = load_checkpoint(best, "cpu", log)["step"] != best_step
    except CheckpointError:
        stale = True
    if stale:
        log(f"{best} is older than the best step {best_step} that {path} records: rewritten")
        save_checkpoint(best, {k: v for k, v in ckpt.items() if k not in ("format", "version")})
    return ckpt


def earlier_run(out: str | Path) -> list[str]:
    """The files of an earlier training run in directory `out` (RUN_FILES present)."""
    return [name for name in RUN_FILES if (Path(out) / name).exists()]


def refuse_earlier_run(out: str | Path) -> None:
    """Refuse to start a fresh run in `out` over an earlier run's files, naming them."""
    found = earlier_run(out)
    if found:
        last = Path(out) / LAST_NAME
        resume = f"resume it (--resume {last}), " if last.exists() else ""
        raise ValueError(
            f"{out} already holds a training run ({', '.join(found)}); {resume}choose a fresh "
            "--out (train.out), or pass --overwrite to replace it"
        )


def resume_text(path: str | Path, ckpt: dict[str, Any], epochs: int) -> str:
    """What a resume from checkpoint `path` continues, for the log."""
    epoch, batch, step = ckpt["epoch"], ckpt["next_batch"], ckpt["step"]
    if epoch >= epochs:
        return (
            f"resumed {path}: it has finished all {epochs} epochs (step {step}), nothing "
            "left to train (raise train.epochs / --epochs to train on)"
        )
    return f"resumed {path} at epoch {epoch + 1} of {epochs}, batch {batch} (step {step})"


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
