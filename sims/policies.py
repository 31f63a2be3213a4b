"""Scripted push and pivot policies (paper Sec. V-A), planned open loop from the episode's
initial state so every backend receives the same actions.

The tool is a cube of edge `a` held by its top face: in the gripper frame it spans
x ∈ [−a/2, a/2], z ∈ [−a, 0], its centre at (0, −a/2). The face that meets the block is its
free face, opposite the grip (gripper-frame z = −a, inward normal −z: `contact_face`), so a
press compresses the cube between the gripper and the block. The tool starts with that face
flush with a side edge of the block that faces −x (the contacted edge, see
`contacted_edge`), at a random place along that edge, `start_gap` away from it.
- push: translate along +x (the table) by `push_step` per control step.
- pivot: press `press_depth` into the contacted edge over `press_steps` steps, then follow
  an arc about the block's bottom vertex farthest along +x (clockwise, the block tips away
  from the tool) through `pivot_arc` rad.
Gaussian noise (`noise_translation`, `noise_rotation`) is added to every action.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sims.config import GenerationConfig
from sims.frames import cross2, rot, transform_points


@dataclass(frozen=True)
class ScriptedPlan:
    """ee_pose0 (3,), actions (max_steps, 3) as gripper deltas (dx, dz, dθ) in the world
    frame, pivot vertex index (−1 for push) and the contacted edge index."""

    ee_pose0: np.ndarray
    actions: np.ndarray
    pivot_vertex: int
    contact_edge: int


def edge_normals(vertices_world: np.ndarray) -> np.ndarray:
    """Outward unit normals (V, 2) of the edges v[i] → v[i+1] of a counter-clockwise polygon."""
    d = np.roll(vertices_world, -1, 0) - vertices_world
    return np.stack([d[:, 1], -d[:, 0]], -1) / np.linalg.norm(d, axis=1, keepdims=True)


def pivot_vertex(vertices_world: np.ndarray) -> int:
    """The block's bottom vertex farthest along +x: the block tips about it, away from the tool."""
    v = vertices_world
    ground = np.flatnonzero(v[:, 1] <= v[:, 1].min() + 1e-9)
    return int(ground[np.argmax(v[ground, 0])])


def contacted_edge(vertices_world: np.ndarray, primitive: str) -> int:
    """Index i of the edge v[i] → v[i+1] the tool starts on. It must face −x.
    push: the edge whose normal points most along −x among edges not facing down (pushing
    +x on a down-facing edge would lift the block).
    pivot: the edge where a press along its inward normal, at its midpoint, turns the block
    hardest clockwise about the pivot vertex (the lever arm of the normal force)."""
    v = vertices_world
    n = edge_normals(v)
    facing = n[:, 0] < -1e-9
    if primitive == "pivot":
        mid = 0.5 * (v + np.roll(v, -1, 0))
        arm = -cross2(mid - v[pivot_vertex(v)], -n)  # clockwise moment per newton
        return int(np.argmax(np.where(facing, arm, -np.inf)))
    score = np.where(facing & (n[:, 1] >= -1e-9), -n[:, 0], -np.inf)
    return int(np.argmax(score))


def tool_corners(ee_pose: np.ndarray, size: float) -> np.ndarray:
    """Tool cross-section corners (..., 4, 2) in the world for gripper poses (..., 3): the
    gripped face's two (gripper-frame z = 0), then the contact face's two (z = −a)."""
    h = size / 2
    local = np.array([[-h, 0.0], [h, 0.0], [h, -size], [-h, -size]])
    return transform_points(ee_pose, local)


@dataclass(frozen=True)
class ContactFace:
    """The tool's contact face in the world (x–z): centre (2,), inward normal (2,) (the
    direction the tool presses), corners (2, 2)."""

    centre: np.ndarray
    normal: np.ndarray
    corners: np.ndarray


def contact_face(ee_pose: np.ndarray, size: float) -> ContactFace:
    """The face opposite the grip (gripper-frame z = −size) for a gripper pose (3,)."""
    theta = float(ee_pose[2])
    normal = np.array([np.sin(theta), -np.cos(theta)])  # the gripper's −z axis
    centre = transform_points(ee_pose, np.array([[0.0, -size]]))[0]
    return ContactFace(centre, normal, tool_corners(ee_pose, size)[2:4])


def _pose_for_face(centre: np.ndarray, inward: np.ndarray, size: float) -> np.ndarray:
    """Gripper pose (3,) whose contact face is centred at `centre` pressing along `inward`."""
    theta = float(np.arctan2(inward[1], inward[0])) + np.pi / 2  # −z_gripper = inward
    return np.array([*(centre - size * inward), theta])


def _start_pose(
    cfg: GenerationConfig, v: np.ndarray, edge: int, upper: bool, rng: np.random.Generator
) -> np.ndarray:
    """Gripper pose with the tool's contact face flush with edge `edge`, `start_gap` away.

    The face centre touches the edge at a random place where the tool clears the table and,
    where the edge is long enough, the whole face lies on the edge: a face hanging past the
    edge's end wraps the corner and presses it instead. A pivot presses the upper half."""
    a, gap, clearance = cfg.tool.size, cfg.policy.start_gap, cfg.policy.clearance
    p0, p1 = v[edge], v[(edge + 1) % len(v)]
    bottom, top = (p0, p1) if p0[1] <= p1[1] else (p1, p0)
    length = float(np.linalg.norm(p1 - p0))
    n_out = edge_normals(v)[edge]
    s = np.linspace(0.0, 1.0, 201)[:, None]  # along the edge from its lower end
    theta = _pose_for_face(bottom, -n_out, a)[2]  # every candidate presses along −n_out
    centre = bottom + (top - bottom) * s + n_out * gap
    poses = np.c_[centre - a * -n_out, np.full(len(s), theta)]
    overhang = np.maximum.reduce(
        [np.zeros(len(s)), a / 2 - s[:, 0] * length, a / 2 - (1 - s[:, 0]) * length]
    )
    clear = tool_corners(poses, a)[..., 1].min(-1) >= clearance
    if not clear.any():
        # Blocks too low for the tool: raise it to the clearance height over the edge centre.
        ee = poses[len(poses) // 2].copy()
        ee[1] += clearance - tool_corners(ee, a)[:, 1].min()
        return ee
    best = overhang[clear].min()
    ok = np.flatnonzero(clear & (overhang <= best + 1e-3))
    if upper:
        ok = ok[len(ok) // 2 :]
    return poses[int(rng.choice(ok))]


def scripted_actions(
    cfg: GenerationConfig,
    primitive: str,
    vertices: np.ndarray,
    block_pose0: np.ndarray,
    rng: np.random.Generator,
) -> ScriptedPlan:
    """Plan the start pose and the noisy action sequence for one episode."""
    pc = cfg.policy
    v = transform_points(block_pose0, vertices)
    edge = contacted_edge(v, primitive)
    ee0 = _start_pose(cfg, v, edge, upper=primitive == "pivot", rng=rng)
    n = pc.max_steps
    actions = np.zeros((n, 3))
    pivot = -1
    if primitive == "push":
        actions[:, 0] = rng.uniform(*pc.push_step)
    elif primitive == "pivot":
        into = contact_face(ee0, cfg.tool.size).normal
        k = min(pc.press_steps, n)
        depth = rng.uniform(*pc.press_depth) + pc.start_gap
        if k:
            actions[:k, :2] = into * depth / k
        pivot = pivot_vertex(v)
        arc_steps = n - k
        dphi = -rng.uniform(*pc.pivot_arc) / max(arc_steps, 1)
        pose = ee0.copy()
        pose[:2] += actions[:k, :2].sum(0)
        for i in range(k, n):
            rel = pose[:2] - v[pivot]
            new_xy = v[pivot] + rot(dphi) @ rel
            actions[i] = [*(new_xy - pose[:2]), dphi]
            pose = np.array([*new_xy, pose[2] + dphi])
    else:
        raise ValueError(f"unknown primitive {primitive!r}; known: push, pivot")
    actions[:, :2] += rng.normal(0.0, pc.noise_translation, (n, 2))
    actions[:, 2] += rng.normal(0.0, pc.noise_rotation, n)
    return ScriptedPlan(ee0, actions, pivot, edge)
