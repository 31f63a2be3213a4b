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

from sims.backends.base import Backend, StepBatch, StepResult
from sims.camera import CameraMissError
from sims.config import GenerationConfig
from sims.frames import transform_points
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


def check_states(cfg: GenerationConfig, batch: StepBatch, worlds: np.ndarray) -> list[str]:
    """Why each of `worlds`' states cannot be recorded ("" when it can): a simulator failure,
    a non-finite state, a runaway block (> `sim.max_speed`), a force blow-up
    (> `sim.max_force`) or deep penetration. One pass over the batch."""
    sim = cfg.sim
    b = batch
    arrays = (b.ee_pose, b.block_pose, b.block_velocity, b.env_force, b.tool_wrench)
    finite = np.isfinite(b.time[worlds])
    for a in arrays:
        finite &= np.all(np.isfinite(a[worlds]).reshape(len(worlds), -1), axis=1)
    speed = np.linalg.norm(b.block_velocity[worlds, :2], axis=1)
    env = np.abs(b.env_force[worlds]).reshape(len(worlds), -1)
    force = np.maximum(np.abs(b.tool_wrench[worlds, :2]).max(1), env.max(1, initial=0.0))
    depth = b.max_penetration[worlds]
    reasons = []
    for j, w in enumerate(worlds):
        if b.failure[w]:
            reasons.append(b.failure[w])
        elif not finite[j]:
            reasons.append("non-finite state or force (simulation exploded)")
        elif speed[j] > sim.max_speed:
            reasons.append(
                f"runaway block velocity {speed[j]:.3g} m/s > sim.max_speed {sim.max_speed}"
            )
        elif force[j] > sim.max_force:
            reasons.append(
                f"force blow-up {force[j]:.3g} N > sim.max_force {sim.max_force} N (the tool "
                "jammed against the block)"
            )
        elif depth[j] > sim.max_penetration:
            reasons.append(
                f"penetration {depth[j] * 1e3:.2f} mm > sim.max_penetration "
                f"{sim.max_penetration * 1e3:.2f} mm"
            )
        else:
            reasons.append("")
    return reasons


def check_state(cfg: GenerationConfig, r: StepResult) -> str:
    """`check_states` of one world's state."""
    return check_states(cfg, StepBatch.stack([r], [len(r.env_force)]), np.zeros(1, int))[0]


def step_rows(
    specs: Sequence[EpisodeSpec], batch: StepBatch, worlds: np.ndarray, clouds: np.ndarray
) -> dict[str, np.ndarray]:
    """The schema fields (world frame, SI; vertex arrays padded to MAX_VERTICES) of
    `worlds`' states, (n, ...) per field, with the camera's clouds (n, N, 3). `action` is
    zero: the runner fills in the action that follows the step."""
    b, n = batch, len(worlds)
    pose = b.block_pose[worlds]
    local = np.zeros((n, MAX_VERTICES, 2))
    for j, w in enumerate(worlds):
        local[j, : specs[w].num_vertices] = specs[w].vertices
    verts = transform_points(pose, local)
    real = np.arange(MAX_VERTICES)[None] < b.num_vertices[worlds, None]
    env = np.where(real[..., None], b.env_force[worlds], 0.0)
    # Padding vertices carry no force, so they add nothing to the ground's wrench.
    wrench = b.tool_wrench[worlds].astype(float)
    mass = np.array([specs[w].mass for w in worlds])
    gravity = np.array([specs[w].gravity for w in worlds])
    return {
        "time": b.time[worlds].astype(np.float64),
        "ee_pose": b.ee_pose[worlds].astype(float),
        "action": np.zeros((n, 3)),
        "block_pose": pose.astype(float),
        "vertex_contact": b.vertex_contact[worlds] & real,
        "env_force": env,
        "tool_force": wrench[:, :2].copy(),
        "tool_point": point_on_line_of_action(wrench, pose[:, :2], b.tool_centroid[worlds]),
        "tool_wrench": wrench,
        "tool_in_contact": b.tool_in_contact[worlds].astype(np.bool_),
        "tool_cloud": clouds,
        "balance_residual": balance_residual(mass, gravity, pose, wrench, verts, env),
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

    def __init__(self, spec: EpisodeSpec, cfg: GenerationConfig, sensed: bool, policy: Policy):
        self.spec, self.cfg, self.sensed, self.policy = spec, cfg, sensed, policy
        self.rng = episode_rng(cfg.seed, spec.index, SENSING_STREAM)
        self.rows: dict[str, list[np.ndarray]] = {k: [] for k in STEP_FIELD_NAMES}
        self.actions: list[np.ndarray] = []
        self.reason = ""
        self.touched = False
        self.without_contact = 0
        self.done = False
        self.next_action: np.ndarray | None = None

    @property
    def steps_recorded(self) -> int:
        return len(self.rows["time"])

    def reject(self, reason: str) -> None:
        self.reason, self.done = reason, True

    def add(self, r: StepResult, row: dict[str, np.ndarray]) -> None:
        """Record a checked state's schema row, then ask the policy what comes next."""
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
        points = self.cfg.camera.points if self.sensed else 0
        validate_steps(steps, spec.num_vertices, points)
        meta.update(status="ok", reason="", num_steps=n)
        return EpisodeResult(spec, "ok", "", steps, meta)


def _sense(
    backend: Backend,
    camera: Any,
    cfg: GenerationConfig,
    batch: StepBatch,
    recs: Sequence[_Recorder],
    worlds: np.ndarray,
) -> tuple[np.ndarray, list[str]]:
    """Clouds (n, N, 3) of `worlds` and, per world, why it could not be sensed ("" if it
    was): the host camera world by world with each episode's sensing generator, the device
    camera for every world of the batch at once."""
    n_pts = 0 if camera is None else cfg.camera.points
    clouds = np.zeros((len(worlds), n_pts, 3), np.float32)
    reasons = [""] * len(worlds)
    if camera is None:
        return clouds, reasons
    if getattr(camera, "on_device", False):
        from sims.camera_device import cloud_seeds

        steps = np.zeros(batch.size, np.int64)
        index = np.zeros(batch.size, np.int64)
        for w, rec in enumerate(recs):
            steps[w], index[w] = rec.steps_recorded, rec.spec.index
        seeds = cloud_seeds(cfg.seed, index, steps)
        cloud, hits = camera.capture(backend.surface_device(), seeds)
        clouds = cloud[worlds]
        for j, w in enumerate(worlds):
            if hits[w] == 0:
                reasons[j] = "camera: camera saw no part of the tool (check camera.position/target)"
        return clouds, reasons
    for j, w in enumerate(worlds):
        try:
            clouds[j] = camera.capture(
                batch.tool_surface_vertices[w], batch.tool_surface_triangles, recs[w].rng
            )
        except CameraMissError as err:
            reasons[j] = f"camera: {err}"
    return clouds, reasons


def _record(
    backend: Backend,
    camera: Any,
    cfg: GenerationConfig,
    specs: Sequence[EpisodeSpec],
    recs: Sequence[_Recorder],
    batch: StepBatch,
    worlds: np.ndarray,
) -> None:
    """Check, sense and record the states of `worlds` (one pass over the batch)."""
    reasons = check_states(cfg, batch, worlds)
    for w, reason in zip(worlds, reasons, strict=True):
        if reason:
            recs[w].reject(reason)
    worlds = np.array([w for w, r in zip(worlds, reasons, strict=True) if not r], int)
    if not len(worlds):
        return
    clouds, missed = _sense(backend, camera, cfg, batch, recs, worlds)
    rows = step_rows(specs, batch, worlds, clouds)
    for j, w in enumerate(worlds):
        if missed[j]:
            recs[w].reject(missed[j])
        else:
            recs[w].add(batch.world(w), {k: v[j] for k, v in rows.items()})


def run_batch(
    backend: Backend,
    specs: Sequence[EpisodeSpec],
    camera: Any,
    cfg: GenerationConfig,
    policies: Sequence[Policy] | None = None,
) -> list[EpisodeResult]:
    """Run episodes through `backend`, each driven by its policy (default:
    `scripted_policy`); each ends on its own: when its policy returns None, the tool has lost
    contact for `policy.contact_lost_steps` steps after touching, or a state is rejected
    (`check_states`, a camera miss). Results come in the order of `specs`.

    Up to `backend.max_worlds` episodes run together; a backend whose worlds restart one at a
    time (`Backend.refills`) takes any number and starts the next episode in a world as soon
    as that world's episode ends, so a long episode never idles the others. `camera`: the
    host `sims.camera.Camera`, a `sims.camera_device.DeviceCamera` (the backend's surfaces
    stay on its device), or None: nothing is sensed (clouds of 0 points), the backend's
    states and labels alone."""
    if not 0 < len(specs) <= (len(specs) if backend.refills else backend.max_worlds):
        raise ValueError(f"{backend.name} takes 1..{backend.max_worlds} episodes, got {len(specs)}")
    policies = policies or [scripted_policy] * len(specs)
    if len(policies) != len(specs):
        raise ValueError(f"{len(policies)} policies for {len(specs)} episodes")
    on_device = getattr(camera, "on_device", False)
    if on_device and not backend.on_device:
        raise ValueError(f"the device camera needs a device backend; {backend.name} is not one")
    if backend.on_device:
        backend.host_surfaces = not on_device
    sensed = camera is not None
    if backend.refills:
        return _run_refilling(backend, specs, camera, cfg, policies)
    recs = [_Recorder(s, cfg, sensed, p) for s, p in zip(specs, policies, strict=True)]
    batch = backend.reset(specs)
    _record(backend, camera, cfg, specs, recs, batch, np.arange(len(specs)))
    while True:
        active = np.array([not r.done for r in recs])
        if not active.any():
            break
        actions = np.stack([r.next_action if not r.done else np.zeros(3) for r in recs])
        batch = backend.step(actions, active)
        _record(backend, camera, cfg, specs, recs, batch, np.flatnonzero(active & batch.valid))
    return [rec.finish(backend) for rec in recs]


def _run_refilling(
    backend: Backend,
    specs: Sequence[EpisodeSpec],
    camera: Any,
    cfg: GenerationConfig,
    policies: Sequence[Policy],
) -> list[EpisodeResult]:
    """`run_batch` on a backend that `refills`: episodes stream through its worlds; a world
    whose episode ended starts the next one in the same `advance` that steps the others."""
    n = min(backend.max_worlds, len(specs))
    waiting = iter(range(len(specs)))
    episode = [-1] * n  # the episode each world runs
    recs: list[_Recorder | None] = [None] * n
    results: list[EpisodeResult | None] = [None] * len(specs)
    while True:
        starts: list[EpisodeSpec | None] = [None] * n
        for w in range(n):
            rec = recs[w]
            if rec is not None and not rec.done:
                continue
            if rec is not None:
                results[episode[w]] = rec.finish(backend)
            i = next(waiting, None)
            recs[w] = None
            if i is not None:
                recs[w] = _Recorder(specs[i], cfg, camera is not None, policies[i])
                episode[w], starts[w] = i, specs[i]
        if all(r is None for r in recs):
            return results
        active = np.array([r is not None and s is None for r, s in zip(recs, starts, strict=True)])
        pairs = zip(recs, active, strict=True)
        actions = np.stack([r.next_action if a else np.zeros(3) for r, a in pairs])
        batch = backend.advance(actions, active, starts)
        started = np.array([s is not None for s in starts])
        worlds = np.flatnonzero((active | started) & batch.valid)
        world_specs = [specs[i] if i >= 0 else None for i in episode]
        _record(backend, camera, cfg, world_specs, recs, batch, worlds)


def run_episode(
    backend: Backend,
    spec: EpisodeSpec,
    camera: Any,
    cfg: GenerationConfig,
    policy: Policy = scripted_policy,
) -> EpisodeResult:
    """Run one episode alone."""
    return run_batch(backend, [spec], camera, cfg, [policy])[0]
