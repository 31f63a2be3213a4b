"""What a training process records about itself and how it runs: library versions and
machine facts (run.json, checkpoints), the TensorBoard writer (a stand-in without
tensorboard), SIGTERM turned into Ctrl-C so an interrupted run saves last.pt."""

from __future__ import annotations

import os
import platform
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sims.signals import Terminated


def versions() -> dict[str, Any]:
    """Library versions and machine facts recorded with every run."""
    import h5py

    try:
        from importlib.metadata import version

        drc_version = version("drc")
    except Exception:
        drc_version = "unknown"
    out = {
        "drc": drc_version,
        "python": sys.version.split()[0],
        "torch": str(torch.__version__),
        "numpy": np.__version__,
        "h5py": h5py.__version__,
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "cpu_count": _cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "cuda": torch.version.cuda if torch.cuda.is_available() else None,
        "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }
    return out


def _cpu_count() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def raise_on_sigterm() -> Any:
    """Make SIGTERM interrupt training like Ctrl-C (last.pt is saved); returns the previous
    handler, or None off the main thread (where signals cannot be set)."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum: int, frame: Any) -> None:
        raise Terminated  # a KeyboardInterrupt: saved like Ctrl-C, `drc train` exits 143

    return signal.signal(signal.SIGTERM, handler)


class NullWriter:
    """Stands in for TensorBoard's SummaryWriter where tensorboard is not installed."""

    def add_scalar(self, *args: Any, **kwargs: Any) -> None:
        pass

    def close(self) -> None:
        pass


def summary_writer(path: Path, purge_step: int | None, log: Callable[[str], None]) -> Any:
    """TensorBoard writer at `path` (events of steps ≥ purge_step dropped on resume)."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        log("tensorboard is not installed: no TensorBoard logs (pip install 'drc[learning]')")
        return NullWriter()
    return SummaryWriter(str(path), purge_step=purge_step)
