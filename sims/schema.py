"""The labeled schema every backend emits (see docs/design.md, "Labeled schema").

One episode = one scripted run: metadata (EpisodeSpec + backend + status) and T+1 control
steps t = 0..T. Step t holds the state at the end of control period t (t = 0: after
settling) and `action[t]`, the commanded gripper delta for t → t+1 (zero at t = T).
Forces are means over the control period ending at `time`. World frame unless said.
Vertex arrays are padded to MAX_VERTICES; `num_vertices` in the metadata says how many count.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from sims.scene import MAX_VERTICES

SCHEMA_VERSION = "1.0"


@dataclass(frozen=True)
class FieldSpec:
    name: str
    shape: tuple[int | str, ...]
    dtype: str
    unit: str
    doc: str


STEP_FIELDS: tuple[FieldSpec, ...] = (
    FieldSpec("time", (), "float64", "s", "simulated time at the end of the control period"),
    FieldSpec("ee_pose", (3,), "float64", "m, m, rad", "gripper x, z, θ"),
    FieldSpec("action", (3,), "float64", "m, m, rad", "commanded gripper delta for t → t+1"),
    FieldSpec("block_pose", (3,), "float64", "m, m, rad", "block CoM x, z, θ"),
    FieldSpec("vertex_contact", (MAX_VERTICES,), "bool", "", "polygon vertex touches the ground"),
    FieldSpec(
        "env_force", (MAX_VERTICES, 2), "float64", "N", "ground force on the block per vertex"
    ),
    FieldSpec("tool_force", (2,), "float64", "N", "total force of the tool on the block"),
    FieldSpec(
        "tool_point",
        (2,),
        "float64",
        "m",
        "point on the tool force's line of action nearest the contact's pressure-weighted centroid",
    ),
    FieldSpec(
        "tool_wrench", (3,), "float64", "N, N, N·m", "tool wrench on the block about its CoM"
    ),
    FieldSpec("tool_in_contact", (), "bool", "", "tool touches the block"),
    FieldSpec("tool_cloud", ("N", 3), "float32", "m", "partial tool point cloud from the camera"),
    FieldSpec(
        "balance_residual",
        (3,),
        "float64",
        "N, N, N·m",
        "gravity + tool wrench + Σ env forces about the CoM (≈ m·a, I·α: dynamics present)",
    ),
)
STEP_FIELD_NAMES = tuple(f.name for f in STEP_FIELDS)


class SchemaError(ValueError):
    """Labels that do not match the schema; the message names the field."""


def validate_steps(steps: dict[str, np.ndarray], num_vertices: int, cloud_points: int) -> int:
    """Check one episode's step arrays against the schema; return T+1 (number of steps)."""
    missing = [f.name for f in STEP_FIELDS if f.name not in steps]
    extra = [k for k in steps if k not in STEP_FIELD_NAMES]
    if missing or extra:
        raise SchemaError(f"step fields missing {missing} / unknown {extra}")
    n = len(steps["time"])
    if n < 1:
        raise SchemaError("an episode needs at least one step")
    for f in STEP_FIELDS:
        arr = steps[f.name]
        want = tuple(cloud_points if d == "N" else d for d in f.shape)
        if arr.shape != (n, *want):
            raise SchemaError(f"field {f.name}: shape {arr.shape}, expected {(n, *want)}")
        if arr.dtype != np.dtype(f.dtype):
            raise SchemaError(f"field {f.name}: dtype {arr.dtype}, expected {f.dtype}")
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            raise SchemaError(f"field {f.name}: non-finite values")
    pad = slice(num_vertices, None)
    if steps["vertex_contact"][:, pad].any() or np.any(steps["env_force"][:, pad] != 0):
        raise SchemaError(f"fields vertex_contact/env_force: padding past vertex {num_vertices}")
    if np.any(np.diff(steps["time"]) <= 0):
        raise SchemaError("field time: must increase")
    return n


def empty_steps(n: int, cloud_points: int) -> dict[str, np.ndarray]:
    """Zero-filled step arrays of the schema's shapes and dtypes."""
    return {
        f.name: np.zeros(
            (n, *(cloud_points if d == "N" else d for d in f.shape)), dtype=np.dtype(f.dtype)
        )
        for f in STEP_FIELDS
    }


def describe_schema() -> list[dict[str, Any]]:
    """The step table as JSON-ready rows (written into every dataset's manifest)."""
    return [
        {"name": f.name, "shape": list(f.shape), "dtype": f.dtype, "unit": f.unit, "doc": f.doc}
        for f in STEP_FIELDS
    ]
