"""Configuration of `drc track` (`[track]`): the greedy pivot force-tracking controller of
paper Sec. VI-C and its fixed-d baseline. No torch import.

Lengths in m, angles in rad, forces in N. d is the distance from the gripper frame's
origin (the tool's top-face centre, our "wrist") to the pivot point.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from learning.config import Device, PredictedContactHeight, Rho
from sims.config import OutDir, Section


class TrackConfig(Section):
    """`drc track`: trials, the arc, the candidate distances d, the force target."""

    checkpoint: str = Field("", description="model checkpoint; empty: <train.out>/best.pt")
    out: OutDir = Field("runs/track", description="report directory (track.json, track.png)")
    trials: int = Field(5, ge=1, le=1000, description="pivot trials (one block each)")
    seed: int = Field(
        1,
        ge=0,
        le=2**31 - 1,
        description="scene seed of the trial blocks (the training data's is `seed`, 0)",
    )
    first_episode: int = Field(0, ge=0, description="scan sampled episodes from this index")
    shape: str = Field(
        "rectangle",
        pattern="^(rectangle|triangle|pentagon)$",
        description="block shape of the trials (the paper: a rectangle)",
    )
    friction_margin: float = Field(
        1.3,
        ge=0.0,
        le=10.0,
        description="keep blocks with μ > margin · lever / push height (they tip, not slide)",
    )
    top_margin: float = Field(
        0.003,
        ge=0.0,
        le=0.05,
        description="m; keep blocks whose tool face ends this far below the contacted edge's top",
    )
    pivot: int = Field(
        -1,
        ge=-1,
        le=4,
        description="pivot vertex index; -1: the bottom vertex farthest from the tool (+x)",
    )
    arc: float = Field(0.35, gt=0.0, le=1.5, description="rad, clockwise arc after the press")
    arc_steps: int = Field(36, ge=1, le=1000, description="control steps along the arc")
    target: Literal["weight", "press"] = Field(
        "weight",
        description="what ν is referred to: 'weight', ν = m·g + target_offset (the paper's "
        "choice); 'press', ν = the force measured after the trial's press + target_offset — a "
        "force the block is known to bear at d0, so the target is one the arc can reach",
    )
    target_offset: float = Field(
        1.5, ge=-50.0, le=50.0, description="N added to the target's reference (paper: 1.5)"
    )
    samples: int = Field(11, ge=1, le=1001, description="candidate d per step")
    d_step: float = Field(
        0.001,
        ge=0.0,
        le=0.02,
        description="m; candidates d_prev + linspace(−d_step, d_step, samples)",
    )
    d_range: tuple[float, float] = Field(
        (-0.015, 0.005),
        description="m; candidates are clipped to d0 + [low, high] (d0: d after the press)",
    )
    rho: Rho = 1e-3
    contact_height: PredictedContactHeight = 0.0
    device: Device = "cpu"
    threads: int = Field(1, ge=0, le=1024, description="torch CPU threads; 0: torch default")

    @model_validator(mode="after")
    def _check(self) -> TrackConfig:
        lo, hi = self.d_range
        if not lo <= 0.0 <= hi:
            raise ValueError(f"track.d_range must contain 0 (low <= 0 <= high), got {self.d_range}")
        return self
