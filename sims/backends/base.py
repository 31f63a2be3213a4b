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
from dataclasses import dataclass, field

import numpy as np

from sims.config import GenerationConfig
from sims.scene import EpisodeSpec


@dataclass
class StepResult:
    """One world's state at the end of a control period (world frame, SI units).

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
        max_penetration: m, deepest interpenetration seen (tool–block, block–ground).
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
    diagnostics: dict[str, float] = field(default_factory=dict)


class SimulationFailure(RuntimeError):
    """A world that cannot go on; the message is recorded as the episode's rejection reason."""


class Backend(ABC):
    """A simulator that advances up to `max_worlds` independent episodes together.

    Lifecycle: `reset(specs)` builds one world per spec, settles it for `spec.settle_time`
    and returns each world's state at t = 0; `step(actions, active)` advances every active
    world by one control period (the gripper follows `actions[i]` exactly, linearly in
    time) and returns its state (None for inactive worlds); `close()` frees resources.
    A world that fails returns a StepResult with `failure` set; the others go on.
    """

    name: str = ""

    def __init__(self, cfg: GenerationConfig):
        self.cfg = cfg

    @property
    def max_worlds(self) -> int:
        """How many episodes `reset` accepts at once."""
        return 1

    @abstractmethod
    def reset(self, specs: Sequence[EpisodeSpec]) -> list[StepResult]: ...

    @abstractmethod
    def step(self, actions: np.ndarray, active: np.ndarray) -> list[StepResult | None]: ...

    def close(self) -> None:  # noqa: B027 - optional hook
        pass

    @staticmethod
    @abstractmethod
    def versions() -> dict[str, str]:
        """Simulator package versions, recorded in every dataset's manifest."""

    def settings(self) -> dict[str, object]:
        """Resolved backend settings (time step, solver, mesh size), for the manifest."""
        return {}


class SingleWorldBackend(Backend):
    """Base for simulators that run one world per instance: implement `_reset_one` and
    `_step_one`; exceptions become the world's failure reason."""

    @abstractmethod
    def _reset_one(self, spec: EpisodeSpec) -> StepResult: ...

    @abstractmethod
    def _step_one(self, action: np.ndarray) -> StepResult: ...

    def reset(self, specs: Sequence[EpisodeSpec]) -> list[StepResult]:
        if len(specs) != 1:
            raise ValueError(f"{self.name} runs one world at a time, got {len(specs)}")
        self._spec = specs[0]
        try:
            return [self._reset_one(specs[0])]
        except Exception as err:  # any simulator error rejects this episode only
            return [_failed(specs[0], f"{type(err).__name__} during reset: {err}")]

    def step(self, actions: np.ndarray, active: np.ndarray) -> list[StepResult | None]:
        if not active[0]:
            return [None]
        try:
            return [self._step_one(np.asarray(actions[0], float))]
        except Exception as err:
            return [_failed(self._spec, f"{type(err).__name__} during step: {err}")]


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


BACKENDS: dict[str, str] = {
    "mujoco": "sims.backends.mujoco_flex:MujocoFlexBackend",
    "drake": "sims.backends.drake_fem:DrakeFemBackend",
    "warp": "sims.backends.warp_fem:WarpFemBackend",
}
"""Registered backends: name → "module:Class", imported on first use."""


class UnknownBackendError(ValueError):
    pass


def backend_class(name: str) -> type[Backend]:
    """The backend class registered under `name` (imports its simulator)."""
    if name not in BACKENDS:
        raise UnknownBackendError(
            f"unknown backend {name!r} (config field `sim.backend`); known: {', '.join(BACKENDS)}"
        )
    module, cls = BACKENDS[name].split(":")
    try:
        mod = importlib.import_module(module)
    except ImportError as err:
        extra = {"mujoco": "mujoco", "drake": "drake", "warp": "warp"}[name]
        raise ImportError(
            f"backend {name!r} needs its simulator: pip install 'drc[{extra}]' ({err})"
        ) from err
    return getattr(mod, cls)


def make_backend(cfg: GenerationConfig) -> Backend:
    return backend_class(cfg.sim.backend)(cfg)
