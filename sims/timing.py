"""An episode's clock, described once (`Timing`, part of every `EpisodeSpec`), and the one
rule that turns it into a backend's substeps (`Timing.stepping`).

The episode is backend-independent: a control period and a settle time, s. Each backend
caps its own time step (`sim.<backend>.dt`); `stepping` shortens that step so that a whole
number of substeps fills the period, never exceeding the cap.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Stepping:
    """A backend's substeps of one episode's clock.

    Fields: control_period (s, one action each), substeps (per control period), dt (s, the
    step taken: control_period / substeps), settle_substeps (of dt, before step 0)."""

    control_period: float
    substeps: int
    dt: float
    settle_substeps: int


@dataclass(frozen=True)
class Timing:
    """When an episode's actions happen, s: `control_period` per commanded gripper delta,
    `settle_time` of holding still before the first recorded state (t = 0)."""

    control_period: float
    settle_time: float

    @classmethod
    def from_config(cls, policy) -> Timing:
        """The timing of a `PolicyConfig` (`policy.control_period`, `policy.settle_time`)."""
        return cls(control_period=policy.control_period, settle_time=policy.settle_time)

    def stepping(self, max_dt: float) -> Stepping:
        """Substeps of at most `max_dt` s (a backend's `sim.<backend>.dt`): the count rounded
        up so the period divides exactly, the settle time rounded to whole substeps."""
        n = max(1, int(np.ceil(self.control_period / max_dt - 1e-9)))
        dt = self.control_period / n
        return Stepping(self.control_period, n, dt, max(0, round(self.settle_time / dt)))
