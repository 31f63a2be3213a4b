"""The press test and the hanging test: the two static checks that define a converged tool.

- press: the tool, hanging straight down (θ = 0), is lowered onto the top face of a resting
  80 × 40 mm block on high friction and pressed `depth` past first touch, then held. Its
  analytic counterpart is a cube compressed between its clamped top face and a flat
  surface: F = E·A·δ/L = E·a·δ (A = a², L = a), for the whole top face held.
- hanging: the tool held clear of everything; after settling, its bottom face should rest
  where the undeformed tool puts it (self-weight sag ρ·g·a²/(2E) ≈ 0.03 mm).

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
from sims.labels import balance_residual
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


def analytic_press_force(tool: Tool, depth: float) -> float:
    """N: E·a·δ for a cube of edge a clamped on its whole top face, pressed δ (m)."""
    return tool.youngs_modulus * tool.size * depth


def _block_spec(cfg: GenerationConfig, tool_bottom: float, actions: np.ndarray) -> EpisodeSpec:
    """Episode 0 of `cfg` with its block replaced by the test block and the tool hanging
    straight down over the block's centre, its bottom face at height `tool_bottom`."""
    base = sample_episode(cfg, 0)
    w, h = BLOCK_SIZE
    poly = np.array([[0, 0], [w, 0], [w, h], [0, h]], float)
    _, centroid, (sxx, szz, sxz) = polygon_moments(poly)
    d2 = base.depth**2 / 12
    m = BLOCK_MASS
    inertia = m * np.array([[d2 + szz, 0, -sxz], [0, sxx + szz, 0], [-sxz, 0, sxx + d2]])
    return dataclasses.replace(
        base,
        primitive="push",
        shape="rectangle",
        shape_params={"width": w, "height": h},
        vertices=poly - centroid,
        mass=m,
        inertia=inertia,
        com_offset=np.zeros(2),
        mu_ground=PRESS_MU_GROUND,
        block_pose0=np.array([0.0, centroid[1], 0.0]),
        ee_pose0=np.array([0.0, tool_bottom + base.tool.size, 0.0]),
        actions=actions,
        pivot_vertex=-1,
        contact_edge=2,
    )


def press_spec(cfg: GenerationConfig, depth: float) -> EpisodeSpec:
    """The press episode: lower the tool START_GAP + depth over PRESS_STEPS, hold HOLD_STEPS."""
    actions = np.zeros((PRESS_STEPS + HOLD_STEPS, 3))
    actions[:PRESS_STEPS, 1] = -(START_GAP + depth) / PRESS_STEPS
    return _block_spec(cfg, BLOCK_SIZE[1] + START_GAP, actions)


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


def run_press(backend: Backend, cfg: GenerationConfig, depth: float) -> PressResult:
    """Run the press episode on `backend` (one world) and reduce its hold phase."""
    spec = press_spec(cfg, depth)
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
    """The hanging tool's bottom face against the undeformed tool: offset (m, |mean
    displacement| in x–z), sag (m, mean downward displacement), tilt (deg, of the face
    about the depth axis), failure (str)."""

    offset: float
    sag: float
    tilt_deg: float
    failure: str = ""


def run_hanging(backend: Backend, cfg: GenerationConfig) -> HangResult:
    """Settle the tool clear of the block, hold HANG_STEPS, measure its bottom face."""
    spec = _block_spec(cfg, BLOCK_SIZE[1] + HANG_CLEARANCE, np.zeros((HANG_STEPS, 3)))
    state = backend.reset([spec]).world(0)
    for a in spec.actions:
        if state.failure:
            break
        state = backend.step(a[None], np.ones(1, bool)).world(0)
    if state.failure:
        nan = float("nan")
        return HangResult(nan, nan, nan, state.failure)
    tool = spec.tool
    local = tool.nodes[tool.surface_nodes]
    bottom = np.abs(local[:, 2] + tool.size) < 1e-9
    rest = gripper_to_world(state.ee_pose, local[bottom])
    now = np.asarray(state.tool_surface_vertices)[bottom]
    disp = (now - rest)[:, [0, 2]]
    mean = disp.mean(0)
    slope = np.polyfit(rest[:, 0], now[:, 2] - rest[:, 2], 1)[0]
    return HangResult(
        offset=float(np.linalg.norm(mean)),
        sag=float(-mean[1]),
        tilt_deg=float(np.degrees(np.arctan(slope))),
    )
