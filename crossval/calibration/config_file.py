"""The calibrated config file: a TOML that `drc generate --config` (and every other command)
reads like any config, holding the generation fields that differ from their defaults (the
fitted options among them) and the provenance as a `[calibration]` table."""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

from crossval.calibration.config import CalibrationProvenance
from sims.config import GenerationConfig


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def toml_tables(data: dict[str, Any], prefix: str = "") -> list[str]:
    """TOML lines of nested dicts: the scalars and lists of a table, then its sub-tables
    (`[prefix.key]`); None values are left out (TOML has no null)."""
    scalars = {k: v for k, v in data.items() if not isinstance(v, dict) and v is not None}
    tables = {k: v for k, v in data.items() if isinstance(v, dict)}
    lines = []
    if scalars or not prefix:
        if prefix:
            lines.append(f"[{prefix}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in scalars.items()]
        lines.append("")
    for k, v in tables.items():
        lines += toml_tables(v, f"{prefix}.{k}" if prefix else k)
    return lines


def _changed(data: dict[str, Any], default: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in data.items():
        if isinstance(v, dict):
            sub = _changed(v, default.get(k, {}))
            if sub:
                out[k] = sub
        elif v != default.get(k):
            out[k] = v
    return out


def calibrated_toml(
    cfg: GenerationConfig,
    header: Sequence[str],
    provenance: CalibrationProvenance,
    out: str,
) -> str:
    """TOML text of the calibrated config: every generation field of `cfg` that differs from
    its default (the fitted options among them), `generate.out` set to `out`, and
    `provenance` as the `[calibration]` table (read by `drc.config`, used by no run); the
    `header` lines as comments on top."""
    dump = cfg.model_dump(mode="json", include=set(GenerationConfig.model_fields))
    default = GenerationConfig().model_dump(mode="json")
    data = _changed(dump, default)
    data.setdefault("generate", {})["out"] = out
    data.pop("sim", None)
    sim = _changed(dump["sim"], default["sim"])
    sim["backend"] = cfg.sim.backend
    backend_opts = sim.pop(cfg.sim.backend, {})
    body = {k: v for k, v in data.items() if k != "generate"}
    ordered: dict[str, Any] = {}
    if "seed" in body:
        ordered["seed"] = body.pop("seed")
    ordered["sim"] = {**sim, cfg.sim.backend: backend_opts}
    ordered.update(body)
    ordered["generate"] = data["generate"]
    ordered["calibration"] = provenance.model_dump(mode="json", exclude_none=True)
    lines = [f"# {h}" if h else "#" for h in header]
    return "\n".join(lines) + "\n" + "\n".join(toml_tables(ordered)).rstrip() + "\n"
