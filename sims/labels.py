"""One way to turn a simulator's contacts into the schema's labels, shared by every backend.

- Ground contacts are grouped by the nearest polygon vertex (in the x–z plane); each
  vertex's force is the sum of its group (a prism corner gives one contact per end face).
- The tool's label is its exact wrench about the CoM; `tool_point` is the point on that
  force's line of action nearest the contact centroid weighted by normal force, so
  (tool_point, tool_force) reproduces the wrench exactly.
- Labels are means over a control period's substeps (`PeriodMean`).
"""

from __future__ import annotations

import numpy as np

from sims.frames import cross2

CONTACT_FORCE_EPS = 1e-6
"""N: a vertex or the tool counts as in contact when its normal force exceeds this."""


def group_by_vertex(
    points: np.ndarray, forces: np.ndarray, vertices_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Sum contact forces (n, 2) at points (n, 2) onto the nearest vertex of (V, 2).

    Returns forces per vertex (V, 2) and whether each vertex carries a normal (+z) force."""
    out = np.zeros((len(vertices_world), 2))
    if len(points):
        d = np.linalg.norm(points[:, None, :] - vertices_world[None], axis=-1)
        np.add.at(out, np.argmin(d, axis=1), forces)
    return out, out[:, 1] > CONTACT_FORCE_EPS


def wrench_about(points: np.ndarray, forces: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Planar wrench (fx, fz, τ) about `centre` (2,) of forces (n, 2) applied at points (n, 2)."""
    f = forces.sum(0) if len(forces) else np.zeros(2)
    tau = cross2(points - centre, forces).sum() if len(forces) else 0.0
    return np.array([f[0], f[1], tau])


def point_on_line_of_action(wrench: np.ndarray, centre: np.ndarray, near: np.ndarray) -> np.ndarray:
    """Point p with (p − centre) × f = τ nearest `near`; `near` itself if the force is ~0.
    Shapes (..., 3), (..., 2), (..., 2) → (..., 2): one world or a batch."""
    wrench, centre, near = (np.asarray(x, float) for x in (wrench, centre, near))
    f, tau = wrench[..., :2], wrench[..., 2]
    ff = np.einsum("...k,...k->...", f, f)
    tiny = ff < CONTACT_FORCE_EPS**2
    r = near - centre
    # Move r along f's normal direction until its moment matches τ.
    n = np.stack([f[..., 1], -f[..., 0]], -1)
    step = (tau - cross2(r, f)) / np.where(tiny, 1.0, ff)
    return np.where(tiny[..., None], near, centre + r + n * step[..., None])


def balance_residual(
    mass: float | np.ndarray,
    gravity: float | np.ndarray,
    block_pose: np.ndarray,
    tool_wrench: np.ndarray,
    vertices_world: np.ndarray,
    env_force: np.ndarray,
) -> np.ndarray:
    """Net wrench on the block about its CoM: gravity + tool + ground; (3,). Batched: mass,
    gravity (B,), block_pose (B, 3), tool_wrench (B, 3), vertices_world and env_force
    (B, V, 2) with zero force past a world's polygon → (B, 3)."""
    block_pose, vertices_world = np.asarray(block_pose, float), np.asarray(vertices_world, float)
    v = vertices_world.shape[-2]
    env = np.asarray(env_force, float)[..., :v, :]
    com = block_pose[..., None, :2]
    ground = np.concatenate([env.sum(-2), cross2(vertices_world - com, env).sum(-1)[..., None]], -1)
    weight = -np.asarray(mass, float) * np.asarray(gravity, float)
    gravity_wrench = np.stack([np.zeros_like(weight), weight, np.zeros_like(weight)], -1)
    return np.asarray(tool_wrench, float) + ground + gravity_wrench


class PeriodMean:
    """Accumulates per-substep contact quantities; `result()` gives control-period means.

    Per substep: ground forces per vertex (V, 2), tool wrench about the CoM (3,), the tool
    contact centroid (2,) with its weight (total normal force, N), and max penetration (m)."""

    def __init__(self, num_vertices: int):
        self.num_vertices = num_vertices
        self.reset()

    def reset(self) -> None:
        self.n = 0
        self.env = np.zeros((self.num_vertices, 2))
        self.wrench = np.zeros(3)
        self.centroid = np.zeros(2)
        self.weight = 0.0
        self.last_centroid = np.zeros(2)
        self.penetration = 0.0

    def add(
        self,
        env_force: np.ndarray,
        tool_wrench: np.ndarray,
        tool_centroid: np.ndarray | None,
        tool_weight: float,
        penetration: float = 0.0,
    ) -> None:
        self.n += 1
        self.env += env_force
        self.wrench += tool_wrench
        if tool_centroid is not None and tool_weight > 0:
            self.centroid += tool_weight * np.asarray(tool_centroid)
            self.weight += tool_weight
            self.last_centroid = np.asarray(tool_centroid, float)
        self.penetration = max(self.penetration, penetration)

    def add_many(
        self,
        env_force: np.ndarray,
        tool_wrench: np.ndarray,
        tool_centroid: np.ndarray,
        tool_weight: np.ndarray,
        penetration: np.ndarray,
    ) -> None:
        """`add` for S substeps at once: env_force (S, V, 2), tool_wrench (S, 3),
        tool_centroid (S, 2) (ignored where tool_weight ≤ CONTACT_FORCE_EPS), tool_weight (S,),
        penetration (S,)."""
        if not len(tool_weight):
            return
        self.n += len(tool_weight)
        self.env += env_force.sum(0)
        self.wrench += tool_wrench.sum(0)
        touch = tool_weight > CONTACT_FORCE_EPS
        if touch.any():
            self.centroid += (tool_weight[touch, None] * tool_centroid[touch]).sum(0)
            self.weight += float(tool_weight[touch].sum())
            self.last_centroid = np.asarray(tool_centroid[touch][-1], float)
        self.penetration = max(self.penetration, float(np.max(penetration)))

    def result(self) -> dict[str, np.ndarray | float | bool]:
        """Means: env_force (V, 2), vertex_contact (V,), tool_wrench (3,), tool_centroid (2,),
        tool_in_contact, max_penetration (float, m): the label fields of a `StepResult`."""
        n = max(self.n, 1)
        env = self.env / n
        centroid = self.centroid / self.weight if self.weight > 0 else self.last_centroid
        return {
            "env_force": env,
            "vertex_contact": env[:, 1] > CONTACT_FORCE_EPS,
            "tool_wrench": self.wrench / n,
            "tool_centroid": centroid,
            "tool_in_contact": bool(np.linalg.norm(self.wrench[:2] / n) > CONTACT_FORCE_EPS),
            "max_penetration": float(self.penetration),
        }
