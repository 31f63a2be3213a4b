"""What the device backends (Newton VBD `warp_fem`, MuJoCo Warp `mujoco_warp`) share: B
worlds of one model on a Warp device advanced one control period at a time.

`DeviceBackend` is their Backend side (reset, step, the surfaces on the device, timings, the
kernel-compiling notice, the device-memory check); `DeviceBatch` their batch: a subclass adds
the physics — writing a period's gripper deltas, the substeps with the device label reduction,
freezing worlds — and this class runs the period (settling, the end-of-episode freeze,
non-finite actions, time bookkeeping) and turns the packed rows into a StepBatch.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import warp as wp

from sims.backends.base import Backend, StepBatch
from sims.config import GenerationConfig
from sims.labels import CONTACT_FORCE_EPS
from sims.scene import MAX_VERTICES, EpisodeSpec

_LOG = logging.getLogger(__name__)
MEMORY_PROBE_WORLDS = 64
MEMORY_MARGIN = 1.15
"""Headroom over the measured bytes per world (solver scratch that grows with contacts)."""


class DeviceMemoryError(ValueError):
    """More worlds than fit in the device's free memory (the message gives the most that fit)."""


class PackedRow:
    """Columns of the per-world row a device backend's `pack_results` kernel writes each
    control period (float64): block pose x, z, θ; velocity ẋ, ż, θ̇; env force per vertex
    (MAX_VERTICES × (fx, fz)) and tool wrench (fx, fz, τ), both means over the period; the tool
    contact's Σ normal weight and Σ weight·(px, pz); penetration (m); failure code."""

    POSE = slice(0, 3)
    VELOCITY = slice(3, 6)
    ENV = slice(6, 6 + 2 * MAX_VERTICES)
    WRENCH = slice(16, 19)
    WEIGHT = 19
    CENTROID = slice(20, 22)
    PENETRATION = 22
    FAILURE = 23
    WIDTH = 24


class DeviceBatch:
    """Control-period logic of B device worlds. Subclasses set, in `__init__`: B, nsub
    (substeps per period), period (s), device, n_settle (settle substeps, one for the batch),
    pose (B, 3) gripper poses at the start of the next period, time (B,) s, frozen_h and
    reported (B,) bool, timing (with "solver", "readback" and "labels" seconds),
    failure_prefix (names the simulator in failure messages), owner (its DeviceBackend),
    out (B, width) float64 and surf_out (B, S) wp.vec3 device arrays that `_run` fills,
    rows (the packed row's named slices, `PackedRow`), failure_reasons (failure code →
    message), specs, surface_tris; and
    implement `_begin_period`, `_run`, `_freeze` (and optionally `_on_rows`)."""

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
    out: Any
    surf_out: Any
    rows: Any
    failure_reasons: dict[int, str]
    specs: list[Any]
    surface_tris: np.ndarray

    def _set_timing(self, specs: Sequence[EpisodeSpec], dt: float) -> None:
        """period (s), nsub, dt (s) and n_settle of a batch: its episodes must share one
        control period and one settle time (ValueError otherwise)."""
        from sims.tool import substeps_per_period

        period = specs[0].control_period
        if any(abs(s.control_period - period) > 1e-12 for s in specs):
            raise ValueError("all episodes of a batch need the same control period")
        self.nsub, self.dt = substeps_per_period(period, dt)
        self.period = period
        settle = {max(0, round(s.settle_time / self.dt)) for s in specs}
        if len(settle) != 1:
            raise ValueError("all episodes of a batch need the same settle time")
        self.n_settle = settle.pop()

    def _begin_period(self, delta: np.ndarray) -> None:
        """Start a control period: every gripper moves by delta (B, 3) from `pose`."""
        raise NotImplementedError

    def _run(self, nsub: int) -> None:
        """`nsub` substeps of every world; the period's labels packed on the device."""
        raise NotImplementedError

    def _freeze(self, mask: np.ndarray) -> None:
        """Hold the worlds in `mask` (B,) still from now on."""
        raise NotImplementedError

    def _on_rows(self, out: np.ndarray, valid: np.ndarray) -> None:
        """Hook: the period's packed rows (B, width) on the host, before they are used."""

    def _host_surfaces(self) -> bool:
        return self.owner.host_surfaces

    def _results(self, active: np.ndarray) -> StepBatch:
        """The period's packed rows and surfaces (one device → host copy each) as a batch;
        a world's failure is reported once, then the world is frozen."""
        t0 = time.perf_counter()
        out = self.out.numpy()
        if self._host_surfaces():
            surf = self.surf_out.numpy().astype(float)
        else:
            surf = np.zeros((self.B, self.surf_out.shape[1], 3))
        t1 = time.perf_counter()
        self.timing["readback"] += t1 - t0
        R = self.rows
        valid = active & ~(self.frozen_h & self.reported)
        codes = out[:, R.FAILURE].astype(int)
        failure = np.array([self.failure_reasons.get(c) if c else None for c in codes], object)
        failure[~valid] = None
        fail_new = valid & (codes != 0) & ~self.reported
        self.reported |= fail_new
        self._on_rows(out, valid)
        env = out[:, R.ENV].reshape(self.B, MAX_VERTICES, 2).copy()
        wrench = out[:, R.WRENCH].copy()
        wsum = out[:, R.WEIGHT]
        centroid = np.zeros((self.B, 2))
        np.divide(out[:, R.CENTROID], wsum[:, None], out=centroid, where=wsum[:, None] > 0)
        batch = StepBatch(
            valid=valid,
            time=self.time.copy(),
            ee_pose=self.pose.copy(),
            block_pose=out[:, R.POSE].copy(),
            block_velocity=out[:, R.VELOCITY].copy(),
            num_vertices=np.array([s.num_vertices for s in self.specs]),
            env_force=env,
            vertex_contact=env[:, :, 1] > CONTACT_FORCE_EPS,
            tool_wrench=wrench,
            tool_centroid=centroid,
            tool_in_contact=np.linalg.norm(wrench[:, :2], axis=1) > CONTACT_FORCE_EPS,
            max_penetration=out[:, R.PENETRATION].copy(),
            tool_surface_vertices=surf,
            tool_surface_triangles=self.surface_tris,
            failure=failure,
        )
        if fail_new.any():
            self._freeze(fail_new & ~self.frozen_h)
        self.timing["labels"] += time.perf_counter() - t1
        return batch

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


class DeviceBackend(Backend):
    """A backend of `max_worlds` worlds on Warp's device `sim.device`. Subclasses set
    `batch_cls` (a DeviceBatch taking (backend, specs)), `kernels` (what compiles, for the
    first-run notice), `opts` (their options section, with `worlds`), and `cache_marker`."""

    batch_cls: type
    kernels = "Warp kernels"

    def __init__(self, cfg: GenerationConfig):
        super().__init__(cfg)
        self.device = cfg.sim.device
        wp.init()
        if self.device.startswith("cuda") and not wp.is_cuda_available():
            raise RuntimeError(f"sim.device = {self.device!r} but Warp sees no CUDA device")
        self._b: Any = None
        self.timing: dict[str, float] = {}
        self.host_surfaces = True
        """Copy the tool surfaces to the host each period (off when a device camera reads
        `surface_device()`: StepBatch.tool_surface_vertices are then zeros)."""
        self._world_bytes: float | None = None
        self._free_bytes = 0

    @property
    def max_worlds(self) -> int:
        return self.opts.worlds

    def cache_marker(self, worlds: int) -> Path:
        """A file in Warp's kernel cache saying this backend's kernels compiled for this
        device (and, where kernels depend on it, batch size)."""
        raise NotImplementedError

    def reset(self, specs: Sequence[EpisodeSpec]) -> StepBatch:
        if not 0 < len(specs) <= self.max_worlds:
            raise ValueError(f"{self.name} takes 1..{self.max_worlds} episodes, got {len(specs)}")
        self.close()
        marker = self.cache_marker(len(specs))
        if not marker.exists():
            _LOG.warning(
                "compiling %s (first run only; cached in %s)…", self.kernels, marker.parent
            )
        t0 = time.perf_counter()
        with wp.ScopedDevice(self.device):
            self._check_device_memory(specs)
            self._b = self.batch_cls(self, list(specs))
            self.timing = {"build": time.perf_counter() - t0}
            results = self._b.settle()
        self.timing["settle"] = time.perf_counter() - t0 - self.timing["build"]
        if not marker.exists():
            marker.parent.mkdir(parents=True, exist_ok=True)
            marker.touch()
        return results

    def step(self, actions: np.ndarray, active: np.ndarray) -> StepBatch:
        if self._b is None:
            raise RuntimeError("step() before reset()")
        with wp.ScopedDevice(self.device):
            return self._b.step(np.asarray(actions, float), np.asarray(active, bool))

    def surface_device(self) -> Any:
        """The tool surfaces at the end of the last control period on the device, (B, S)
        wp.vec3, m, world frame, in the order of `Tool.surface_nodes`; overwritten by the next
        `step`."""
        if self._b is None:
            raise RuntimeError("surface_device() before reset()")
        return self._b.surf_out

    def timings(self) -> dict[str, float]:
        """Seconds since the last `reset`: build, settle, solver (substeps with the device
        labels), readback (device → host), labels (host batch assembly); the substep count
        and the batch's own counters."""
        out = dict(self.timing)
        if self._b is not None:
            out.update(self._b.timing, substeps_per_period=self._b.nsub)
        return out

    def close(self) -> None:
        self._b = None

    def _check_device_memory(self, specs: Sequence[EpisodeSpec]) -> None:
        """On CUDA, refuse a batch that cannot fit the device's free memory before building
        it, saying the largest world count that fits: the bytes a world takes are measured
        once by building `MEMORY_PROBE_WORLDS` worlds and running one substep."""
        dev = wp.get_device(self.device)
        if not dev.is_cuda or len(specs) <= MEMORY_PROBE_WORLDS:
            return
        if self._world_bytes is None:
            free = dev.free_memory
            used0 = wp.get_mempool_used_mem_current(dev)
            probe = self.batch_cls(self, list(specs[:MEMORY_PROBE_WORLDS]))
            probe._run(1)
            wp.synchronize_device(dev)
            used = wp.get_mempool_used_mem_current(dev) - used0
            self._world_bytes = max(used, 1) / MEMORY_PROBE_WORLDS
            self._free_bytes = free
            del probe
        need = self._world_bytes * len(specs) * MEMORY_MARGIN
        if need > self._free_bytes:
            fit = int(self._free_bytes / (self._world_bytes * MEMORY_MARGIN))
            raise DeviceMemoryError(
                f"sim.{self.name}.worlds = {len(specs)} worlds need ≈ {need / 2**30:.1f} GiB on "
                f"{self.device} ({self._world_bytes / 2**20:.2f} MiB a world, measured) but "
                f"{self._free_bytes / 2**30:.1f} GiB are free: at most {fit} worlds fit; set "
                f"sim.{self.name}.worlds ≤ {fit}"
            )
