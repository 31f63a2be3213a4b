"""The full run configuration: generation sections (sims.config) plus the sections of the
learning and cross-validation stages. One TOML file configures a whole pipeline."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import Field

from crossval.calibration.config import CalibrateConfig, CalibrationProvenance
from crossval.config import CrossvalRunConfig
from sims.config import parse_config, read_toml, set_dotted
from tracking.config import TrackConfig
from viz.config import RenderConfig


class Config(CrossvalRunConfig):
    """Every section of a drc TOML file: generation, train, evaluate, crossval, track,
    render, calibrate (and a calibrated config's provenance)."""

    track: TrackConfig = TrackConfig()
    render: RenderConfig = RenderConfig()
    calibrate: CalibrateConfig = CalibrateConfig()
    calibration: CalibrationProvenance | None = Field(
        None,
        description="provenance of a calibrated config (`drc calibrate`: reference, versions, "
        "sets, agreement, commit); recorded, never used by a run",
    )


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> Config:
    """Read a TOML config and apply dotted overrides (e.g. {"sim.backend": "drake"})."""
    data = read_toml(path) if path else {}
    for key, value in (overrides or {}).items():
        set_dotted(data, key, value)
    return parse_config(Config, data)
