"""The one interface every simulator backend implements, and the registry that picks one by
name (`sim.backend` in config). Importing this module imports no simulator: a backend's
module is imported only when its name is asked for.

A backend adds physics, nothing else: the scene, the actions, the sensing (camera), the
label conventions (`sims.labels`), validation and writing are shared.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sims.config import BACKENDS, GenerationConfig, backend_engine
from sims.scene import MAX_VERTICES, EpisodeSpec


@dataclass
class StepResult:
    """One world's state at the end of a control period (world frame, SI units): what a
    one-world simulator produces; `StepBatch.stack` batches them.

    Fields:
        time: simulated time, s (0 at the end of settling).
        ee_pose: (3,) gripper x, z, θ — the tool's top-face centre.
        block_pose: (3,) block CoM x, z, θ.
        block_velocity: (3,) CoM ẋ, ż (m/s), θ̇ (rad/s) at the period's end.
        env_force: (V, 2) mean ground force on the block per polygon vertex over the period.
        vertex_contact: (V,) bool, the vertex carried ground force during the period.
        tool_wrench: (3,) mean tool wrench on the block about its CoM (fx, fz, τ).
        tool_centroid: (2,) normal-force-weighted centroid of the tool–block contact.
        tool_in_contact: the tool pushed on the block during the period.
        max_penetration: m, deepest interpenetration seen (`sims.tool.penetration_depth`).
        tool_surface_vertices: (n, 3) deformed tool surface, world frame (y = depth axis).
        tool_surface_triangles: (m, 3) int, outward-facing triangles into those vertices.
        failure: None, or why this world cannot go on (NaN, solver failure, ...).
    """

    time: float
    ee_pose: np.ndarray
    block_pose: np.ndarray
    block_velocity: np.ndarray
    env_force: np.ndarray
    vertex_contact: np.ndarray
    tool_wrench: np.ndarray
    tool_centroid: np.ndarray
    tool_in_contact: bool
    max_penetration: float
    tool_surface_vertices: np.ndarray
    tool_surface_triangles: np.ndarray
    failure: str | None = None


@dataclass
class StepBatch:
    """The states of B worlds at the end of a control period (world frame, SI units).

    Fields (B worlds, V = MAX_VERTICES, S surface vertices, K surface triangles):
        valid: (B,) bool — the world holds a state this period (inactive worlds do not).
        time: (B,) s, 0 at the end of settling.
        ee_pose: (B, 3) gripper x, z (m), θ (rad): the tool's top-face centre.
        block_pose: (B, 3) block CoM x, z (m), θ (rad).
        block_velocity: (B, 3) CoM ẋ, ż (m/s), θ̇ (rad/s) at the period's end.
        num_vertices: (B,) int, each block's polygon vertex count (≤ V).
        env_force: (B, V, 2) N, mean ground force per polygon vertex over the period (0 past
            num_vertices).
        vertex_contact: (B, V) bool, the vertex carried ground force during the period.
        tool_wrench: (B, 3) mean tool wrench on the block about its CoM: fx, fz (N), τ (N·m).
        tool_centroid: (B, 2) m, normal-force-weighted centroid of the tool–block contact.
        tool_in_contact: (B,) bool, the tool pushed on the block during the period.
        max_penetration: (B,) m, deepest interpenetration (`sims.tool.penetration_depth`).
        tool_surface_vertices: (B, S, 3) m, deformed tool surface (y = depth axis).
        tool_surface_triangles: (K, 3) int, outward triangles into each world's S vertices.
        failure: (B,) object array of None or why that world cannot go on.
    """

    valid: np.ndarray
    time: np.ndarray
    ee_pose: np.ndarray
    block_pose: np.ndarray
    block_velocity: np.ndarray
    num_vertices: np.ndarray
    env_force: np.ndarray
    vertex_contact: np.ndarray
    tool_wrench: np.ndarray
    tool_centroid: np.ndarray
    tool_in_contact: np.ndarray
    max_penetration: np.ndarray
    tool_surface_vertices: np.ndarray
    tool_surface_triangles: np.ndarray
    failure: np.ndarray

    @property
    def size(self) -> int:
        return len(self.valid)

    def world(self, i: int) -> StepResult:
        """World i's state as a StepResult (vertex arrays cut to its polygon); views, no copy."""
        v = int(self.num_vertices[i])
        return StepResult(
            time=float(self.time[i]),
            ee_pose=self.ee_pose[i],
            block_pose=self.block_pose[i],
            block_velocity=self.block_velocity[i],
            env_force=self.env_force[i, :v],
            vertex_contact=self.vertex_contact[i, :v],
            tool_wrench=self.tool_wrench[i],
            tool_centroid=self.tool_centroid[i],
            tool_in_contact=bool(self.tool_in_contact[i]),
            max_penetration=float(self.max_penetration[i]),
            tool_surface_vertices=self.tool_surface_vertices[i],
            tool_surface_triangles=self.tool_surface_triangles,
            failure=self.failure[i],
        )

    @classmethod
    def stack(cls, states: Sequence[StepResult | None], num_vertices: Sequence[int]) -> StepBatch:
        """Batch per-world states (None: an inactive world, zeros in its rows)."""
        b = len(states)
        ref = next((s for s in states if s is not None), None)
        n_surf = 0 if ref is None else len(ref.tool_surface_vertices)
        out = cls.empty(b, n_surf, num_vertices)
        if ref is not None:
            out.tool_surface_triangles = np.asarray(ref.tool_surface_triangles)
        for i, s in enumerate(states):
            if s is None:
                continue
            v = len(s.env_force)
            out.valid[i] = True
            out.time[i] = s.time
            out.ee_pose[i] = s.ee_pose
            out.block_pose[i] = s.block_pose
            out.block_velocity[i] = s.block_velocity
            out.env_force[i, :v] = s.env_force
            out.vertex_contact[i, :v] = s.vertex_contact
            out.tool_wrench[i] = s.tool_wrench
            out.tool_centroid[i] = s.tool_centroid
            out.tool_in_contact[i] = s.tool_in_contact
            out.max_penetration[i] = s.max_penetration
            if len(s.tool_surface_vertices) == n_surf:
                out.tool_surface_vertices[i] = s.tool_surface_vertices
            out.failure[i] = s.failure
        return out

    @classmethod
    def empty(cls, b: int, surface_vertices: int, num_vertices: Sequence[int]) -> StepBatch:
        """A batch of b invalid worlds (zeros), to be filled in."""
        v = MAX_VERTICES
        return cls(
            valid=np.zeros(b, bool),
            time=np.zeros(b),
            ee_pose=np.zeros((b, 3)),
            block_pose=np.zeros((b, 3)),
            block_velocity=np.zeros((b, 3)),
            num_vertices=np.asarray(num_vertices, int),
            env_force=np.zeros((b, v, 2)),
            vertex_contact=np.zeros((b, v), bool),
            tool_wrench=np.zeros((b, 3)),
            tool_centroid=np.zeros((b, 2)),
            tool_in_contact=np.zeros(b, bool),
            max_penetration=np.zeros(b),
            tool_surface_vertices=np.zeros((b, surface_vertices, 3)),
            tool_surface_triangles=np.zeros((0, 3), int),
            failure=np.full(b, None, object),
        )


class SimulationFailure(RuntimeError):
    """A world that cannot go on; the message is recorded as the episode's rejection reason."""


class Backend(ABC):
    """A simulator that advances up to `max_worlds` independent episodes together.

    Lifecycle: `reset(specs)` builds one world per spec, settles it for `spec.settle_time`
    and returns each world's state at t = 0; `step(actions, active)` advances every active
    world by one control period (the gripper follows `actions[i]` exactly, linearly in
    time) and returns the batch of states (`valid` false for inactive worlds); `close()`
    frees resources. A world that fails carries its `failure`; the others go on. A backend
    whose states live on a device (`on_device`) also hands its surfaces over there
    (`surface_device()`).
    """

    name: str = ""
    refills: bool = False
    """Whether one world can start a new episode while the others go on (`advance`): the
    runner then streams any number of episodes through `max_worlds` worlds."""
    on_device: bool = False
    """Whether the states live on a Warp device (`DeviceBackend`): then `surface_device()`
    hands the tool surfaces over where they are, for the device camera."""

    def __init__(self, cfg: GenerationConfig):
        self.cfg = cfg

    @property
    def max_worlds(self) -> int:
        """How many episodes `reset` accepts at once."""
        return 1

    @abstractmethod
    def reset(self, specs: Sequence[EpisodeSpec]) -> StepBatch: ...

    @abstractmethod
    def step(self, actions: np.ndarray, active: np.ndarray) -> StepBatch:
        """Advance by one control period: actions (B, 3) gripper deltas (m, m, rad), active
        (B,) bool."""

    def advance(
        self,
        actions: np.ndarray,
        active: np.ndarray,
        starts: Sequence[EpisodeSpec | None],
    ) -> StepBatch:
        """`step` for backends that `refills`: world i builds and settles `starts[i]` (its
        state at t = 0) where that is not None, else steps if `active[i]`."""
        raise NotImplementedError(f"{self.name} worlds cannot restart one at a time")

    def surface_device(self) -> Any:
        """The tool surfaces at the end of the last control period where the states live,
        (B, S) wp.vec3 (m, world frame, `Tool.surface_nodes` order), for a backend that is
        `on_device`; a host backend's surfaces are `StepBatch.tool_surface_vertices` only."""
        raise NotImplementedError(
            f"{self.name} keeps its states on the host (on_device is False): its tool surfaces "
            "are StepBatch.tool_surface_vertices"
        )

    def close(self) -> None:  # noqa: B027 - optional hook
        pass

    @staticmethod
    @abstractmethod
    def versions() -> dict[str, str]:
        """Simulator package versions, recorded in every dataset's manifest."""

    def settings(self) -> dict[str, object]:
        """Resolved backend settings (time step, solver, mesh size), for the manifest."""
        return {}

    def timings(self) -> dict[str, float]:
        """Seconds spent per stage since the last `reset` (build, solver, readback, labels),
        where the backend measures them; {} otherwise."""
        return {}


class SingleWorldBackend(Backend):
    """Base for simulators that run one world per instance: implement `_reset_one` and
    `_step_one`; exceptions become the world's failure reason."""

    @abstractmethod
    def _reset_one(self, spec: EpisodeSpec) -> StepResult: ...

    @abstractmethod
    def _step_one(self, action: np.ndarray) -> StepResult: ...

    def reset(self, specs: Sequence[EpisodeSpec]) -> StepBatch:
        if len(specs) != 1:
            raise ValueError(f"{self.name} runs one world at a time, got {len(specs)}")
        self._spec = specs[0]
        try:
            state = self._reset_one(specs[0])
        except Exception as err:  # any simulator error rejects this episode only
            state = _failed(specs[0], f"{type(err).__name__} during reset: {err}")
        return StepBatch.stack([state], [self._spec.num_vertices])

    def step(self, actions: np.ndarray, active: np.ndarray) -> StepBatch:
        state = None
        if active[0]:
            try:
                state = self._step_one(np.asarray(actions[0], float))
            except Exception as err:
                state = _failed(self._spec, f"{type(err).__name__} during step: {err}")
        return StepBatch.stack([state], [self._spec.num_vertices])


class ThreadedWorlds(Backend):
    """`worlds` one-world backends (`world_cls`, a SingleWorldBackend) advanced together, each
    world's control period on a thread of one pool: for simulators that release the GIL while
    they step (MuJoCo). Each world is its own simulator instance, so a batched episode gives
    bitwise the labels it gives alone."""

    world_cls: type[SingleWorldBackend]
    refills = True

    def __init__(self, cfg: GenerationConfig, worlds: int):
        super().__init__(cfg)
        from concurrent.futures import ThreadPoolExecutor

        self._worlds = [self.world_cls(cfg) for _ in range(worlds)]
        self._pool = ThreadPoolExecutor(worlds) if worlds > 1 else None
        self._nv: list[int] = [0] * worlds
        self._n = 0  # worlds in use since the last reset

    @property
    def max_worlds(self) -> int:
        return len(self._worlds)

    def _map(self, fn, items):
        return list(self._pool.map(fn, items) if self._pool else map(fn, items))

    def reset(self, specs: Sequence[EpisodeSpec]) -> StepBatch:
        if not 0 < len(specs) <= self.max_worlds:
            raise ValueError(f"{self.name} takes 1..{self.max_worlds} episodes, got {len(specs)}")
        self._n = len(specs)
        return self.advance(np.zeros((self._n, 3)), np.zeros(self._n, bool), specs)

    def step(self, actions: np.ndarray, active: np.ndarray) -> StepBatch:
        return self.advance(actions, active, [None] * self._n)

    def advance(
        self,
        actions: np.ndarray,
        active: np.ndarray,
        starts: Sequence[EpisodeSpec | None],
    ) -> StepBatch:
        n = len(starts)
        if not 0 < n <= self.max_worlds:
            raise ValueError(f"{self.name} takes 1..{self.max_worlds} worlds, got {n}")
        if np.shape(actions) != (n, 3) or np.shape(active) != (n,):
            raise ValueError(f"actions must be ({n}, 3) and active ({n},)")
        self._n = n
        for i, spec in enumerate(starts):
            if spec is not None:
                self._nv[i] = spec.num_vertices

        def one(i: int) -> StepResult | None:
            world = self._worlds[i]
            if starts[i] is not None:
                return world.reset([starts[i]]).world(0)
            if not active[i]:
                return None
            return world.step(actions[i : i + 1], active[i : i + 1]).world(0)

        return StepBatch.stack(self._map(one, range(n)), self._nv[:n])

    def settings(self) -> dict[str, object]:
        return {**self._worlds[0].settings(), "worlds": self.max_worlds}

    def close(self) -> None:
        for w in self._worlds:
            w.close()
        if self._pool:
            self._pool.shutdown()
            self._pool = None


def _failed(spec: EpisodeSpec, reason: str) -> StepResult:
    v = spec.num_vertices
    return StepResult(
        time=float("nan"),
        ee_pose=spec.ee_pose0.copy(),
        block_pose=spec.block_pose0.copy(),
        block_velocity=np.zeros(3),
        env_force=np.zeros((v, 2)),
        vertex_contact=np.zeros(v, bool),
        tool_wrench=np.zeros(3),
        tool_centroid=np.zeros(2),
        tool_in_contact=False,
        max_penetration=0.0,
        tool_surface_vertices=np.zeros((0, 3)),
        tool_surface_triangles=np.zeros((0, 3), int),
        failure=reason,
    )


class UnknownBackendError(ValueError):
    pass


def backend_class(name: str, engine: str | None = None) -> type[Backend]:
    """The backend class registered under `name` (`sims.config.BACKENDS`), or its `engine`
    (`sims.config.backend_engine` says which one a config runs); imports its simulator."""
    if name not in BACKENDS:
        raise UnknownBackendError(
            f"unknown backend {name!r} (config field `sim.backend`); known: {', '.join(BACKENDS)}"
        )
    entry = BACKENDS[name]
    target, extra = entry.target, entry.extra
    if engine is not None:
        engines = {e: (t, x) for e, t, x in entry.engines}
        if engine not in engines:
            raise UnknownBackendError(
                f"backend {name!r} has no engine {engine!r}; known: {', '.join(engines) or '-'}"
            )
        target, extra = engines[engine]
    module, cls = target.split(":")
    try:
        mod = importlib.import_module(module)
    except ImportError as err:
        raise ImportError(
            f"backend {name!r} needs its simulator: pip install 'drc[{extra}]' ({err})"
        ) from err
    return getattr(mod, cls)


def config_backend_class(cfg: GenerationConfig) -> type[Backend]:
    """The backend class a config runs (`sim.backend` and, where it has several, its engine)."""
    return backend_class(cfg.sim.backend, backend_engine(cfg.sim))


def make_backend(cfg: GenerationConfig) -> Backend:
    return config_backend_class(cfg)(cfg)
