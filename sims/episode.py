"""The one episode runner: episodes through a backend, each driven by a policy (scripted
replay by default), their states turned into schema arrays.

This is the one place where the reset, sensing (the shared camera), label assembly,
validation, rejection and the end-of-episode rule happen, for every backend and batch size:
generation, `drc agree`, force tracking (a closed-loop policy) and the benchmarks use it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sims.backends.base import Backend, StepResult
from sims.camera import Camera, CameraMissError
from sims.config import GenerationConfig
from sims.labels import balance_residual, point_on_line_of_action
from sims.scene import MAX_VERTICES, EpisodeSpec, episode_rng
from sims.schema import SCHEMA_VERSION, STEP_FIELD_NAMES, validate_steps

SENSING_STREAM = 1


@dataclass
class EpisodeResult:
    """One episode's outcome: status "ok" with `steps` (schema arrays over T+1 steps), or
    "rejected" with `reason` and no steps. `metadata` is the JSON-ready description."""

    spec: EpisodeSpec
    status: str
    reason: str
    steps: dict[str, np.ndarray] | None
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def num_steps(self) -> int:
        return 0 if self.steps is None else len(self.steps["time"])


def check_state(cfg: GenerationConfig, r: StepResult) -> str:
    """Why a backend state cannot be recorded ("" when it can): a simulator failure, a
    non-finite state, a runaway block (> `sim.max_speed`), a force blow-up (> `sim.max_force`)
    or deep penetration."""
    sim = cfg.sim
    if r.failure:
        return r.failure
    arrays = (r.ee_pose, r.block_pose, r.block_velocity, r.env_force, r.tool_wrench)
    if not all(np.all(np.isfinite(a)) for a in arrays) or not np.isfinite(r.time):
        return "non-finite state or force (simulation exploded)"
    speed = float(np.linalg.norm(r.block_velocity[:2]))
    if speed > sim.max_speed:
        return f"runaway block velocity {speed:.3g} m/s > sim.max_speed {sim.max_speed}"
    force = max(float(np.abs(r.tool_wrench[:2]).max()), float(np.abs(r.env_force).max(initial=0)))
    if force > sim.max_force:
        return (
            f"force blow-up {force:.3g} N > sim.max_force {sim.max_force} N (the tool jammed "
            "against the block)"
        )
    if r.max_penetration > sim.max_penetration:
        return (
            f"penetration {r.max_penetration * 1e3:.2f} mm > sim.max_penetration "
            f"{sim.max_penetration * 1e3:.2f} mm"
        )
    return ""


def step_row(spec: EpisodeSpec, r: StepResult, cloud: np.ndarray) -> dict[str, np.ndarray]:
    """One step's schema fields (world frame, SI; vertex arrays padded to MAX_VERTICES)
    from a backend state and the camera's cloud (N, 3) of it. `action` is zero: the
    runner fills in the action that follows the step."""
    v = spec.num_vertices
    verts = spec.vertices_world(r.block_pose)
    env = np.zeros((MAX_VERTICES, 2))
    env[:v] = r.env_force
    contact = np.zeros(MAX_VERTICES, bool)
    contact[:v] = r.vertex_contact
    wrench = np.asarray(r.tool_wrench, float)
    return {
        "time": np.float64(r.time),
        "ee_pose": np.asarray(r.ee_pose, float),
        "action": np.zeros(3),
        "block_pose": np.asarray(r.block_pose, float),
        "vertex_contact": contact,
        "env_force": env,
        "tool_force": wrench[:2].copy(),
        "tool_point": point_on_line_of_action(wrench, r.block_pose[:2], r.tool_centroid),
        "tool_wrench": wrench,
        "tool_in_contact": np.bool_(r.tool_in_contact),
        "tool_cloud": cloud,
        "balance_residual": balance_residual(
            spec.mass, spec.gravity, r.block_pose, wrench, verts, r.env_force
        ),
    }


@dataclass
class Observation:
    """What a policy sees after each recorded step of one episode (world frame, SI).

    Fields: t (steps taken; 0 = after settling), spec, state (the backend's StepResult),
    row (the schema row just recorded: step fields, the camera's cloud included), done (the
    episode ends here: the action a policy returns is not used)."""

    t: int
    spec: EpisodeSpec
    state: StepResult
    row: dict[str, np.ndarray]
    done: bool


Policy = Callable[[Observation], "np.ndarray | None"]
"""A policy maps an observation to the next gripper delta (3,) (dx, dz m, dθ rad; world
frame), or None to end the episode."""


def scripted_policy(obs: Observation) -> np.ndarray | None:
    """Replay the episode's planned actions (`EpisodeSpec.actions`), then stop."""
    actions = obs.spec.actions
    return actions[obs.t] if obs.t < len(actions) else None


class _Recorder:
    """Collects one world's states; decides when its episode ends or is rejected."""

    def __init__(
        self, spec: EpisodeSpec, cfg: GenerationConfig, camera: Camera | None, policy: Policy
    ):
        self.spec, self.cfg, self.camera, self.policy = spec, cfg, camera, policy
        self.rng = episode_rng(cfg.seed, spec.index, SENSING_STREAM)
        self.rows: dict[str, list[np.ndarray]] = {k: [] for k in STEP_FIELD_NAMES}
        self.actions: list[np.ndarray] = []
        self.reason = ""
        self.touched = False
        self.without_contact = 0
        self.done = False
        self.next_action: np.ndarray | None = None

    def add(self, r: StepResult) -> None:
        """Record a state (or reject the episode), then ask the policy what comes next."""
        reason = check_state(self.cfg, r)
        if reason:
            self.reason, self.done = reason, True
            return
        if self.camera is None:  # states only: no sensing, clouds of 0 points
            cloud = np.zeros((0, 3))
        else:
            try:
                cloud = self.camera.capture(
                    r.tool_surface_vertices, r.tool_surface_triangles, self.rng
                )
            except CameraMissError as err:
                self.reason, self.done = f"camera: {err}", True
                return
        row = step_row(self.spec, r, cloud)
        for k, val in row.items():
            self.rows[k].append(val)
        self.touched |= r.tool_in_contact
        self.without_contact = 0 if r.tool_in_contact else self.without_contact + 1
        if self.touched and self.without_contact >= self.cfg.policy.contact_lost_steps:
            self.done = True
        t = len(self.rows["time"]) - 1
        action = self.policy(Observation(t, self.spec, r, row, self.done))
        if action is None:
            self.done = True
        elif not self.done:
            self.next_action = np.asarray(action, float)
            self.actions.append(self.next_action)

    def finish(self, backend: Backend) -> EpisodeResult:
        spec = self.spec
        meta = {
            "schema_version": SCHEMA_VERSION,
            "backend": backend.name,
            "backend_versions": backend.versions(),
            **spec.to_metadata(),
            "num_vertices": spec.num_vertices,
        }
        n = len(self.rows["time"])
        if not self.reason and not self.touched:
            self.reason = "the tool never touched the block"
        if self.reason:
            meta.update(status="rejected", reason=self.reason, steps_before_rejection=n)
            return EpisodeResult(spec, "rejected", self.reason, None, meta)
        steps = {k: np.stack(v) for k, v in self.rows.items()}
        if n > 1:
            steps["action"][: n - 1] = np.stack(self.actions[: n - 1])
        steps["tool_cloud"] = steps["tool_cloud"].astype(np.float32)
        points = 0 if self.camera is None else self.cfg.camera.points
        validate_steps(steps, spec.num_vertices, points)
        meta.update(status="ok", reason="", num_steps=n)
        return EpisodeResult(spec, "ok", "", steps, meta)


def run_batch(
    backend: Backend,
    specs: Sequence[EpisodeSpec],
    camera: Camera | None,
    cfg: GenerationConfig,
    policies: Sequence[Policy] | None = None,
) -> list[EpisodeResult]:
    """Run up to `backend.max_worlds` episodes together, each driven by its policy
    (default: `scripted_policy`); each ends on its own: when its policy returns None, the
    tool has lost contact for `policy.contact_lost_steps` steps after touching, or a state
    is rejected (`check_state`, a camera miss). With `camera` None nothing is sensed (the
    clouds have 0 points): the backend's states and labels alone, for benchmarks."""
    if not 0 < len(specs) <= backend.max_worlds:
        raise ValueError(f"{backend.name} takes 1..{backend.max_worlds} episodes, got {len(specs)}")
    policies = policies or [scripted_policy] * len(specs)
    if len(policies) != len(specs):
        raise ValueError(f"{len(policies)} policies for {len(specs)} episodes")
    recs = [_Recorder(s, cfg, camera, p) for s, p in zip(specs, policies, strict=True)]
    batch = backend.reset(specs)
    for i, rec in enumerate(recs):
        rec.add(batch.world(i))
    while True:
        active = np.array([not r.done for r in recs])
        if not active.any():
            break
        actions = np.stack([r.next_action if not r.done else np.zeros(3) for r in recs])
        batch = backend.step(actions, active)
        for i in np.flatnonzero(active & batch.valid):
            recs[i].add(batch.world(i))
    return [rec.finish(backend) for rec in recs]


def run_episode(
    backend: Backend,
    spec: EpisodeSpec,
    camera: Camera | None,
    cfg: GenerationConfig,
    policy: Policy = scripted_policy,
) -> EpisodeResult:
    """Run one episode alone."""
    return run_batch(backend, [spec], camera, cfg, [policy])[0]
