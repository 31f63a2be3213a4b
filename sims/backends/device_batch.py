"""What the device backends (Newton VBD `warp_fem`, MuJoCo Warp `mujoco_warp`) share: B
worlds of one model on a Warp device advanced one control period at a time.

`DeviceBackend` is their Backend side (reset, step, the surfaces on the device, timings, the
kernel-compiling notice, the device-memory check); `DeviceBatch` their batch. The batch owns
the per-world arrays (`WorldArrays`, the Warp struct every kernel of theirs takes first;
`allocate_worlds`), the host bookkeeping, the period (settling, the end-of-episode freeze,
non-finite actions, time), the substep loop that captures one substep as a graph and replays
it, and the readback of the packed rows into a StepBatch. A backend's subclass adds the
physics only: its model, one substep with its device label reduction, the packing of its
state into the row, and what freezing a world needs.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import warp as wp

from sims.backends import _device_kernels as K
from sims.backends._device_kernels import PackedRow, WorldArrays
from sims.backends.base import Backend, StepBatch
from sims.config import GenerationConfig
from sims.labels import CONTACT_FORCE_EPS
from sims.scene import MAX_VERTICES, EpisodeSpec

_LOG = logging.getLogger(__name__)
MEMORY_PROBE_WORLDS = 64
MEMORY_MARGIN = 1.15
"""Headroom over the measured bytes per world (solver scratch that grows with contacts)."""

__all__ = [
    "DeviceBackend",
    "DeviceBatch",
    "DeviceMemoryError",
    "PackedRow",
    "WorldArrays",
    "allocate_worlds",
]


class DeviceMemoryError(ValueError):
    """More worlds than fit in the device's free memory (the message gives the most that fit)."""


def allocate_worlds(
    specs: Sequence[EpisodeSpec], surface: np.ndarray, width: int, device: str
) -> WorldArrays:
    """The `WorldArrays` of one world per spec on `device`: blocks and grippers as the specs
    start them, the accumulators zero; `surface` (S,) indexes a world's positions, `width` is
    the packed row's W."""
    B = len(specs)
    nv = np.array([s.num_vertices for s in specs], np.int32)
    verts = np.zeros((B, K.MAX_VERTS, 2), np.float32)
    for w, s in enumerate(specs):
        verts[w, : s.num_vertices] = s.vertices
    ee0 = np.stack([s.ee_pose0 for s in specs]).astype(np.float32)
    worlds = WorldArrays()
    worlds.nverts = wp.array(nv, dtype=int, device=device)
    worlds.verts = wp.array(verts, dtype=wp.vec2, device=device)
    worlds.half_depth = wp.array([s.depth / 2 for s in specs], dtype=float, device=device)
    worlds.pose_from = wp.array(ee0, dtype=wp.vec3, device=device)
    worlds.pose_delta = wp.zeros(B, dtype=wp.vec3, device=device)
    worlds.frozen = wp.zeros(B, dtype=wp.int32, device=device)
    worlds.env = wp.zeros((B, K.MAX_VERTS), dtype=wp.vec2d, device=device)
    worlds.tool_acc = wp.zeros((B, K.TOOL_FIELDS), dtype=wp.float64, device=device)
    worlds.pen = wp.zeros(B, dtype=float, device=device)
    worlds.fail = wp.zeros(B, dtype=wp.int32, device=device)
    worlds.out = wp.zeros((B, width), dtype=wp.float64, device=device)
    worlds.surface = wp.array(np.asarray(surface, np.int32), dtype=wp.int32, device=device)
    worlds.surf_out = wp.zeros((B, len(surface)), dtype=wp.vec3, device=device)
    return worlds


class DeviceBatch:
    """B worlds of one device model advanced a control period at a time.

    A subclass calls this `__init__` first (it resolves the timing: `nsub` substeps of `dt`
    s per control `period` s, `n_settle` settle substeps), then builds its model, sets
    `w = allocate_worlds(...)` and `surface_tris` (K, 3), and implements `_substep`
    (one substep of every world with its device label reduction, captured as a graph and
    replayed), `_pack` (the block's state into `w.out`; the labels are packed after it) and
    `_surface_positions`; `_begin_period`, `_start_substeps`, `_hold` and `_on_rows` are hooks.
    Class attributes: `rows` (the packed row's named columns), `failure_reasons` (failure code →
    message), `failure_prefix` (names the simulator in failure messages).

    Host state: `pose` (B, 3) gripper poses at the start of the next period (float64),
    `time` (B,) s, `frozen_h` and `reported` (B,) bool (held still; failure returned),
    `timing`: seconds of "solver", "readback", "labels" and the "substeps" run.
    """

    rows: ClassVar[type[PackedRow]] = PackedRow
    failure_reasons: ClassVar[dict[int, str]] = {}
    failure_prefix = "device"
    w: WorldArrays
    surface_tris: np.ndarray

    def __init__(
        self, owner: DeviceBackend, specs: Sequence[EpisodeSpec], dt: float, graph_capture: bool
    ):
        self.owner, self.specs = owner, list(specs)
        self.device = owner.device
        self.B = len(specs)
        self._set_timing(specs, dt)
        self.pose = np.stack([s.ee_pose0 for s in specs])
        self.time = np.zeros(self.B)
        self.reported = np.zeros(self.B, bool)
        self.frozen_h = np.zeros(self.B, bool)
        self.graph: Any = None
        self.capture = graph_capture
        self.timing: dict[str, float] = {
            "solver": 0.0,
            "readback": 0.0,
            "labels": 0.0,
            "substeps": 0,
        }

    def _set_timing(self, specs: Sequence[EpisodeSpec], dt: float) -> None:
        """period (s), nsub, dt (s) and n_settle of a batch (`Timing.stepping` of at most `dt`
        s): its episodes must share one timing (ValueError otherwise)."""
        timing = specs[0].timing
        differ = {(s.timing.control_period, s.timing.settle_time) for s in specs}
        if len(differ) > 1:
            got = ", ".join(f"{p} s / {t} s" for p, t in sorted(differ))
            raise ValueError(
                f"all episodes of a batch need one control period / settle time: {got}"
            )
        st = timing.stepping(dt)
        self.period, self.nsub, self.dt, self.n_settle = (
            st.control_period,
            st.substeps,
            st.dt,
            st.settle_substeps,
        )

    # ------------------------------------------------------------------ the physics
    def _substep(self) -> None:
        """One substep of every world of `dt` s, its labels reduced into `w` on the device.
        Only device work: it is captured once as a graph and replayed."""
        raise NotImplementedError

    def _pack(self) -> None:
        """The block's pose and velocity at the period's end (and the backend's own columns)
        into `w.out`; the label columns are packed after it (`pack_labels`)."""
        raise NotImplementedError

    def _surface_positions(self) -> Any:
        """(B, N) wp.vec3 world positions that `w.surface` indexes (m, world frame)."""
        raise NotImplementedError

    def _begin_period(self, delta: np.ndarray) -> None:
        """Start a control period: every gripper moves by delta (B, 3) from `pose`."""
        self.w.pose_from.assign(self.pose.astype(np.float32))
        self.w.pose_delta.assign(delta.astype(np.float32))

    def _start_substeps(self, nsub: int) -> None:
        """Hook: before the `nsub` substeps of a period run."""

    def _hold(self, mask: np.ndarray) -> None:
        """Hook: what the backend needs before the worlds in `mask` (B,) are frozen."""

    def _on_rows(self, out: np.ndarray, valid: np.ndarray) -> None:
        """Hook: the period's packed rows (B, width) on the host, before they are used."""

    def _launch(self, kernel: Any, dim: Any, *inputs: Any, outputs: Sequence[Any] = ()) -> None:
        """Launch a device kernel over `dim` threads on the batch's device: every kernel of
        the device backends takes the batch's `WorldArrays` (`w`) first, then `inputs` and
        `outputs`."""
        wp.launch(kernel, dim, inputs=[self.w, *inputs], outputs=list(outputs), device=self.device)

    # ------------------------------------------------------------------ the period
    def _run(self, nsub: int) -> None:
        """`nsub` substeps along the current deltas; the period's state and labels are then
        packed into `w.out` and the surfaces gathered into `w.surf_out`."""
        w = self.w
        w.env.zero_()
        w.tool_acc.zero_()
        w.pen.zero_()
        self._start_substeps(nsub)
        for _ in range(nsub):
            self._advance()
        self._pack()
        self._launch(K.pack_labels, self.B, 1.0 / max(nsub, 1))
        self._launch(K.gather_surface, (self.B, w.surf_out.shape[1]), self._surface_positions())

    def _advance(self) -> None:
        """One substep: the captured graph replayed, captured first where capture is on (not on
        the batch's first substep, whose launches load the kernels)."""
        if self.graph is None and self.capture and self.timing["substeps"] > 0:
            self.graph = self._capture()
        if self.graph is not None:
            wp.capture_launch(self.graph)
        else:
            self._substep()
        self.timing["substeps"] += 1

    def _capture(self) -> Any:
        """One substep captured as a graph (not run); None, and capture off, where it fails."""
        try:
            with wp.ScopedCapture(device=self.device) as cap:
                self._substep()
        except Exception as err:  # eager launches are slower, not wrong
            _LOG.warning("graph capture failed (%s); launching kernels one by one", err)
            self.capture = False
            return None
        return cap.graph

    def _freeze(self, mask: np.ndarray) -> None:
        """Hold the worlds in `mask` (B,) still from now on."""
        self._hold(mask)
        self.frozen_h |= mask
        self.w.frozen.assign(self.frozen_h.astype(np.int32))

    def _host_surfaces(self) -> bool:
        return self.owner.host_surfaces

    def _results(self, active: np.ndarray) -> StepBatch:
        """The period's packed rows and surfaces (one device → host copy each) as a batch;
        a world's failure is reported once, then the world is frozen."""
        t0 = time.perf_counter()
        out = self.w.out.numpy()
        if self._host_surfaces():
            surf = self.w.surf_out.numpy().astype(float)
        else:
            surf = np.zeros((self.B, self.w.surf_out.shape[1], 3))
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
    on_device = True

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
        return self._b.w.surf_out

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
