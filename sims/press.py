"""The press test and the hanging test: the two static checks that define a converged tool.

- press: the tool, hanging straight down (θ = 0), is lowered onto the top face of a resting
  80 × 40 mm block on high friction and pressed `depth` past first touch, then held. Its
  analytic counterpart is a cube compressed between its clamped top face and a flat
  surface: F = E·A·δ/L = E·a·δ (A = a², L = a), for the whole top face held.
- hanging: the tool held clear of everything; after settling, its bottom face should rest
  where the undeformed tool puts it (self-weight sag ρ·g·a²/(2E) ≈ 0.03 mm).
- dynamic press: the tool lowered at a constant speed v onto the same block; against a
  slower press of the same backend (REFERENCE_SPEED) at equal depths, its force's
  rate-dependent part, whose Kelvin–Voigt counterpart (stress E·ε + β·E·ε̇ for damping time
  β) is β·E·A·v/L = β·E·a·v.

Both drive a backend directly (reset/step, no camera) from the same `EpisodeSpec` a dataset
would use, so they measure exactly the physics generation runs with. `bench/press.py`
sweeps mesh, time step and solver iterations with them; the tests check the defaults.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from sims.backends.base import Backend
from sims.config import GenerationConfig
from sims.frames import rot, transform_points
from sims.labels import balance_residual
from sims.policies import pose_for_face
from sims.scene import EpisodeSpec, polygon_moments, sample_episode
from sims.tool import Tool, gripper_to_world

BLOCK_SIZE = (0.08, 0.04)
"""m, width and height of the pressed block (rectangle)."""
BLOCK_MASS = 0.35  # kg
PRESS_MU_GROUND = 1.0
"""Block–ground friction: a few newtons of press cannot slide the block."""
START_GAP = 0.001  # m between the tool's bottom face and the block's top at t = 0
PRESS_STEPS = 5  # control steps to go from the gap to `depth`
HOLD_STEPS = 8  # control steps held at `depth`; the last HOLD_MEAN_STEPS are averaged
HOLD_MEAN_STEPS = 4
HANG_STEPS = 4  # control steps held after settling in the hanging test
HANG_CLEARANCE = 0.02  # m between the hanging tool's bottom face and the block's top
DYNAMIC_DEPTH = 0.004  # m past first touch where the constant-speed press ends
DYNAMIC_WINDOW_FROM = 0.001
"""m: the dynamic press averages the control periods that start at least this deep (the
contact has formed; before it the viscous force is still building up)."""
MAX_TILT = np.radians(60.0)
"""rad: the steepest top face `_block_polygon` builds (a press along its normal stays on it)."""
REFERENCE_SPEED = 0.005
"""m/s of the slow press a dynamic press is compared with. The viscous force is linear in
speed: Drake gives the same 20 mm/s figure to 0.6 % against 1, 2 and 5 mm/s references."""


def analytic_press_force(tool: Tool, depth: float) -> float:
    """N: E·a·δ for a cube of edge a clamped on its whole top face, pressed δ (m)."""
    return tool.youngs_modulus * tool.size * depth


DAMPING_OPTIONS = {
    "drake": "stiffness_damping",
    "mujoco": "damping",
    "warp": "stiffness_damping",
}
"""Each backend's option (in `sim.<backend>`) holding the tool's damping time β, s."""


def damping_time(cfg: GenerationConfig) -> float:
    """s: the tool's material damping time β in `cfg`'s backend."""
    backend = cfg.sim.backend
    return float(getattr(getattr(cfg.sim, backend), DAMPING_OPTIONS[backend]))


def analytic_viscous_force(tool: Tool, speed: float, damping_time: float) -> float:
    """N: β·E·a·v, the viscous force of a Kelvin–Voigt cube (stress E·ε + β·E·ε̇) of edge a
    clamped on its whole top face and pressed at `speed` v (m/s), damping time β (s)."""
    return damping_time * tool.youngs_modulus * tool.size * speed


def _block_polygon(tilt: float) -> np.ndarray:
    """The test block (4, 2), counter-clockwise: BLOCK_SIZE's rectangle whose top edge rises
    towards −x at `tilt` rad (0: the rectangle), so the top face's outward normal is tilted
    `tilt` from +z towards +x."""
    if not 0.0 <= tilt <= MAX_TILT:
        raise ValueError(f"press tilt must be in [0, {MAX_TILT:.3f}] rad, got {tilt}")
    w, h = BLOCK_SIZE
    return np.array([[0, 0], [w, 0], [w, h], [0, h + w * np.tan(tilt)]], float)


def _block_spec(
    cfg: GenerationConfig, clearance: float, actions: np.ndarray, tilt: float = 0.0
) -> EpisodeSpec:
    """Episode 0 of `cfg` with its block replaced by the test block (`_block_polygon`) and the
    tool's free face parallel to the block's top face, `clearance` m above its centre, the
    tool tilted `tilt` rad (θ = −tilt) so that it presses along the face's inward normal."""
    base = sample_episode(cfg, 0)
    poly = _block_polygon(tilt)
    _, centroid, (sxx, szz, sxz) = polygon_moments(poly)
    d2 = base.depth**2 / 12
    m = BLOCK_MASS
    inertia = m * np.array([[d2 + szz, 0, -sxz], [0, sxx + szz, 0], [-sxz, 0, sxx + d2]])
    vertices = poly - centroid
    block_pose0 = np.array([0.0, centroid[1], 0.0])
    top = transform_points(block_pose0, vertices[2:4]).mean(0)  # top face centre, world
    normal = np.array([np.sin(tilt), np.cos(tilt)])  # its outward normal
    ee0 = pose_for_face(top + clearance * normal, -normal, base.tool.size)
    w, h = BLOCK_SIZE
    return dataclasses.replace(
        base,
        primitive="push",
        shape="rectangle" if tilt == 0.0 else "wedge",
        shape_params={"width": w, "height": h, **({"tilt": tilt} if tilt else {})},
        vertices=vertices,
        mass=m,
        inertia=inertia,
        com_offset=np.zeros(2),
        mu_ground=PRESS_MU_GROUND,
        block_pose0=block_pose0,
        ee_pose0=ee0,
        actions=actions,
        pivot_vertex=-1,
        contact_edge=2,
    )


def _press_actions(steps: int, per_step: float, tilt: float) -> np.ndarray:
    """(steps, 3) gripper deltas moving `per_step` m along the tilted face's inward normal."""
    actions = np.zeros((steps, 3))
    actions[:, :2] = per_step * np.array([-np.sin(tilt), -np.cos(tilt)])
    return actions


def press_spec(cfg: GenerationConfig, depth: float, tilt: float = 0.0) -> EpisodeSpec:
    """The press episode: move the tool START_GAP + depth into the block's top face over
    PRESS_STEPS, hold HOLD_STEPS; the tool and the face tilted `tilt` rad."""
    actions = np.zeros((PRESS_STEPS + HOLD_STEPS, 3))
    actions[:PRESS_STEPS] = _press_actions(PRESS_STEPS, (START_GAP + depth) / PRESS_STEPS, tilt)
    return _block_spec(cfg, START_GAP, actions, tilt)


@dataclass(frozen=True)
class PressResult:
    """Fields: depth (m past first touch); force (N, mean |tool force| over the last
    HOLD_MEAN_STEPS); swing (N, peak-to-peak of the per-step tool force over the hold);
    residual (N, max |balance residual (x, z)| over the last HOLD_MEAN_STEPS); moment_residual
    (N·m, likewise);
    penetration (m, deepest over the run); hold_forces (HOLD_STEPS,) N; failure (str)."""

    depth: float
    force: float
    swing: float
    residual: float
    moment_residual: float
    penetration: float
    hold_forces: np.ndarray
    failure: str = ""

    @property
    def swing_rel(self) -> float:
        return self.swing / self.force if self.force > 0 else float("inf")


def run_press(
    backend: Backend, cfg: GenerationConfig, depth: float, tilt: float = 0.0
) -> PressResult:
    """Run the press episode on `backend` (one world) and reduce its hold phase."""
    spec = press_spec(cfg, depth, tilt)
    states = [backend.reset([spec]).world(0)]
    for a in spec.actions:
        if states[-1].failure:
            break
        states.append(backend.step(a[None], np.ones(1, bool)).world(0))
    bad = next((s.failure for s in states if s.failure), "")
    if bad:
        nan = float("nan")
        return PressResult(depth, nan, nan, nan, nan, nan, np.zeros(0), bad)
    hold = states[-HOLD_STEPS:]
    forces = np.array([np.linalg.norm(s.tool_wrench[:2]) for s in hold])
    # The block's balance once the press has stopped (the first hold steps still carry the
    # deceleration of the press); the swing is taken over the whole hold.
    res = np.array(
        [
            balance_residual(
                spec.mass,
                spec.gravity,
                s.block_pose,
                s.tool_wrench,
                spec.vertices_world(s.block_pose),
                s.env_force,
            )
            for s in hold[-HOLD_MEAN_STEPS:]
        ]
    )
    return PressResult(
        depth=depth,
        force=float(forces[-HOLD_MEAN_STEPS:].mean()),
        swing=float(forces.max() - forces.min()),
        residual=float(np.abs(res[:, :2]).max()),
        moment_residual=float(np.abs(res[:, 2]).max()),
        penetration=float(max(s.max_penetration for s in states)),
        hold_forces=forces,
    )


@dataclass(frozen=True)
class HangResult:
    """The hanging tool's free face against the undeformed tool, in the gripper frame:
    offset (m, |mean displacement| in x–z), sag (m, mean displacement along the tool's axis,
    away from the grip), tilt (deg, the face's rotation about the depth axis), failure (str)."""

    offset: float
    sag: float
    tilt_deg: float
    failure: str = ""


def simulated_tool(backend: Backend, spec: EpisodeSpec) -> Tool:
    """The tool `backend` simulates for `spec`: `spec.tool.simulated(sim.<backend>)`, its
    mesh that of the surfaces the backend reports (e.g. at `sim.drake.tool_cells`)."""
    return spec.tool.simulated(getattr(backend.cfg.sim, backend.name))


def run_hanging(backend: Backend, cfg: GenerationConfig, tilt: float = 0.0) -> HangResult:
    """Settle the tool clear of the block, tilted `tilt` rad, hold HANG_STEPS, measure the
    free face of the tool the backend simulates (`simulated_tool`)."""
    spec = _block_spec(cfg, HANG_CLEARANCE, np.zeros((HANG_STEPS, 3)), tilt)
    state = backend.reset([spec]).world(0)
    for a in spec.actions:
        if state.failure:
            break
        state = backend.step(a[None], np.ones(1, bool)).world(0)
    if state.failure:
        nan = float("nan")
        return HangResult(nan, nan, nan, state.failure)
    tool = simulated_tool(backend, spec)
    local = tool.nodes[tool.surface_nodes]
    free = np.abs(local[:, 2] + tool.size) < 1e-9
    rest = gripper_to_world(state.ee_pose, local[free])
    now = np.asarray(state.tool_surface_vertices)[free]
    # World x–z displacements into the gripper frame (x along the face, z along the axis).
    disp = (now - rest)[:, [0, 2]] @ rot(state.ee_pose[2])
    mean = disp.mean(0)
    slope = np.polyfit(local[free, 0], disp[:, 1], 1)[0]
    return HangResult(
        offset=float(np.linalg.norm(mean)),
        sag=float(-mean[1]),
        tilt_deg=float(np.degrees(np.arctan(slope))),
    )


def dynamic_press_spec(cfg: GenerationConfig, speed: float) -> EpisodeSpec:
    """The tool lowered at a constant `speed` (m/s) from START_GAP above the block until it is
    DYNAMIC_DEPTH past first touch (whole control periods, so it may end a little deeper)."""
    if not speed > 0:
        raise ValueError(f"dynamic press speed must be > 0 m/s, got {speed}")
    per_step = speed * cfg.policy.control_period
    steps = int(np.ceil((START_GAP + DYNAMIC_DEPTH) / per_step - 1e-9))
    return _block_spec(cfg, START_GAP, _press_actions(steps, per_step, 0.0))


@dataclass(frozen=True)
class DynamicPressResult:
    """Fields: speed (m/s); depths (n,) m past first touch (commanded) at the middle of each
    control period that starts at least DYNAMIC_WINDOW_FROM deep; forces (n,) N, the mean
    |tool force| over each of those periods; failure (str)."""

    speed: float
    depths: np.ndarray
    forces: np.ndarray
    failure: str = ""


def run_dynamic_press(backend: Backend, cfg: GenerationConfig, speed: float) -> DynamicPressResult:
    """Run the constant-speed press on `backend` (one world); the in-contact periods' forces."""
    spec = dynamic_press_spec(cfg, speed)
    state = backend.reset([spec]).world(0)
    per_step = speed * spec.timing.control_period
    depths, forces = [], []
    for k, a in enumerate(spec.actions):
        if state.failure:
            break
        state = backend.step(a[None], np.ones(1, bool)).world(0)
        start = k * per_step - START_GAP  # depth past first touch when period k began
        if start >= DYNAMIC_WINDOW_FROM - 1e-12:
            depths.append(start + per_step / 2)
            forces.append(float(np.linalg.norm(state.tool_wrench[:2])))
    if state.failure:
        return DynamicPressResult(speed, np.zeros(0), np.zeros(0), state.failure)
    return DynamicPressResult(speed, np.array(depths), np.array(forces))


def viscous_force(fast: DynamicPressResult, slow: DynamicPressResult) -> float:
    """N: the rate-dependent part of the `fast` press's force, from a slower press of the same
    backend and settings: the mean over the fast window of F_fast(δ) − F_slow(δ) (F_slow
    interpolated to the fast depths), times v/(v − v_slow) — a Kelvin–Voigt force c·v is
    linear in speed, so this is c·v at the fast speed; the elastic part cancels."""
    if fast.failure or slow.failure:
        return float("nan")
    if not slow.speed < fast.speed:
        raise ValueError(f"reference speed {slow.speed} m/s must be below {fast.speed} m/s")
    lo, hi = slow.depths.min(), slow.depths.max()
    if fast.depths.min() < lo - 1e-12 or fast.depths.max() > hi + 1e-12:
        raise ValueError("the reference press does not cover the fast press's depths")
    ref = np.interp(fast.depths, slow.depths, slow.forces)
    return float(np.mean(fast.forces - ref) * fast.speed / (fast.speed - slow.speed))


def measure_viscous_force(
    backend: Backend, cfg: GenerationConfig, speed: float, reference: float = REFERENCE_SPEED
) -> float:
    """N: `viscous_force` of presses at `speed` and at `reference` m/s on `backend`."""
    return viscous_force(
        run_dynamic_press(backend, cfg, speed), run_dynamic_press(backend, cfg, reference)
    )
