"""JSON output shared by every layer: `jsonable` (numpy and paths to plain JSON values) and
`write_json` / `write_text` (atomic: a temporary file in the same directory, fsync, then a
rename, so a reader never sees half a file; see `sims.diskio.write_bytes`)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np


def jsonable(x: Any) -> Any:
    """A JSON-ready copy of `x`: arrays → lists, numpy scalars → Python numbers, paths →
    strings, config sections → their JSON dump, non-finite floats → None (JSON has no
    NaN); dict keys starting with "_"
    (in-memory data kept beside a result) are dropped."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items() if not str(k).startswith("_")}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        return jsonable(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, Path):
        return str(x)
    if hasattr(x, "model_dump"):  # a config section (pydantic model)
        return x.model_dump(mode="json")
    return x


def write_text(path: str | Path, text: str) -> Path:
    """Write `text` to `path` atomically (creating its directory); returns the path. The
    temporary file is named after this process, so concurrent writers do not collide; a
    failed write (a full disk) raises `sims.diskio.WriteFailed` naming the path and the
    bytes needed, and leaves nothing partial."""
    from sims.diskio import write_bytes

    return write_bytes(path, text.encode())


def write_json(path: str | Path, data: Any) -> Path:
    """Write `jsonable(data)` as indented JSON to `path` atomically; returns the path."""
    return write_text(path, json.dumps(jsonable(data), indent=1))
