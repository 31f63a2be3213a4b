"""The `[render]` section of a drc TOML file: how `drc render` draws (all fields optional)."""

from __future__ import annotations

from typing import Any

from pydantic import Field

from learning.config import Device, PredictedContactHeight, Rho
from sims.config import Section, parse_config, set_dotted


class RenderConfig(Section):
    """Frame size, force arrows and the model-prediction overlay of `drc render`."""

    width: int = Field(
        640, ge=160, le=3840, description="px per panel (MP4 rounds to a multiple of 16)"
    )
    height: int = Field(400, ge=112, le=2160, description="px (MP4: a multiple of 16)")
    fps: float = Field(0.0, ge=0.0, le=240.0, description="frames per s; 0 = 1 / control_period")
    force_scale: float = Field(
        0.0, ge=0.0, le=1.0, description="m of arrow per N; 0 = fitted to the largest force"
    )
    cloud: bool = Field(True, description="draw the tool's camera cloud")
    quality: int = Field(8, ge=1, le=10, description="MP4 quality (imageio's 1..10 scale)")
    rho: Rho = 1e-3  # of the --checkpoint overlay's CQP
    contact_height: PredictedContactHeight = 0.0
    device: Device = "cpu"  # of the --checkpoint overlay's model


def render_config(data: dict[str, Any], overrides: dict[str, Any]) -> RenderConfig:
    """RenderConfig from a TOML dict's `[render]` table and `render.*` dotted overrides."""
    section = dict(data.get("render", {}))
    wrapped = {"render": section}
    for key, value in overrides.items():
        if key.startswith("render."):
            set_dotted(wrapped, key, value)
    return parse_config(_RenderFile, wrapped).render


class _RenderFile(Section):
    render: RenderConfig = RenderConfig()
