"""What the batches of the device backends (Newton VBD `warp_fem`, MuJoCo Warp
`mujoco_warp`) share: B worlds of one model on a Warp device advanced one control period at
a time. A subclass adds the physics — writing a period's gripper deltas, the substeps with the
device label reduction, freezing worlds, reading the packed rows back — and this class runs
the period: settling, the end-of-episode freeze, non-finite actions, the time bookkeeping.
"""

from __future__ import annotations

import time

import numpy as np
import warp as wp

from sims.backends.base import StepBatch


class DeviceBatch:
    """Control-period logic of B device worlds. Subclasses set, in `__init__`: B, nsub
    (substeps per period), period (s), device, n_settle (settle substeps, one for the batch),
    pose (B, 3) gripper poses at the start of the next period, time (B,) s, frozen_h and
    reported (B,) bool, timing (with "solver" seconds), failure_prefix (names the simulator in
    failure messages); and implement `_begin_period`, `_run`, `_freeze`, `_results`."""

    B: int
    nsub: int
    period: float
    device: str
    n_settle: int
    pose: np.ndarray
    time: np.ndarray
    frozen_h: np.ndarray
    reported: np.ndarray
    timing: dict[str, float]
    failure_prefix: str

    def _begin_period(self, delta: np.ndarray) -> None:
        """Start a control period: every gripper moves by delta (B, 3) from `pose`."""
        raise NotImplementedError

    def _run(self, nsub: int) -> None:
        """`nsub` substeps of every world; the period's labels packed on the device."""
        raise NotImplementedError

    def _freeze(self, mask: np.ndarray) -> None:
        """Hold the worlds in `mask` (B,) still from now on."""
        raise NotImplementedError

    def _results(self, active: np.ndarray) -> StepBatch:
        """The period's packed rows as a StepBatch (one device → host copy)."""
        raise NotImplementedError

    def settle(self) -> StepBatch:
        """Hold every gripper still for the settle time; step 0 averages its last period."""
        t0 = time.perf_counter()
        self._begin_period(np.zeros((self.B, 3)))
        n = self.n_settle
        last = min(n, self.nsub)
        rest = n - last
        while rest > 0:
            k = min(rest, self.nsub)
            self._run(k)
            rest -= k
        self._run(last)
        wp.synchronize_device(self.device)
        self.timing["solver"] += time.perf_counter() - t0
        return self._results(np.ones(self.B, bool))

    def step(self, actions: np.ndarray, active: np.ndarray) -> StepBatch:
        """One control period: gripper deltas (B, 3) for the active worlds (B,); finished or
        failed worlds are frozen, and a non-finite action fails its world alone."""
        B = self.B
        if actions.shape != (B, 3) or active.shape != (B,):
            raise ValueError(f"actions must be ({B}, 3) and active ({B},)")
        act = np.where(active[:, None], actions, 0.0)
        bad = ~np.all(np.isfinite(act), axis=1)
        act[bad] = 0.0
        newly = (~active | bad) & ~self.frozen_h
        if newly.any():
            self._freeze(newly)
        t0 = time.perf_counter()
        self._begin_period(act)
        self._run(self.nsub)
        wp.synchronize_device(self.device)
        self.timing["solver"] += time.perf_counter() - t0
        self.pose = self.pose + act
        self.time = self.time + self.period
        res = self._results(active)
        for w in np.flatnonzero(bad & active):
            res.failure[w] = f"{self.failure_prefix}: non-finite action (bad input)"
            self.reported[w] = True
        return res
