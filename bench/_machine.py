"""The machine a benchmark ran on, for its JSON: CPU model, core count, load, versions."""

from __future__ import annotations

import importlib.metadata as md
import os
import platform
from collections.abc import Iterable
from pathlib import Path
from typing import Any


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo), else what `platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine(packages: Iterable[str], **extra: Any) -> dict[str, Any]:
    """Platform, Python, CPU, cores, load average at the start and the versions of
    `packages` (None where not installed), plus `extra` fields."""
    versions = {}
    for pkg in packages:
        try:
            versions[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            versions[pkg] = None
    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "loadavg_start": list(os.getloadavg()),
        "versions": versions,
        **extra,
    }
