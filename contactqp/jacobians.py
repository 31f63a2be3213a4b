"""Planar contact Jacobians and the gravity wrench (numpy; broadcast over leading dims).

Conventions: x along the table, z up; θ counter-clockwise (R = [[c, -s], [s, c]] on
(x, z)); a planar wrench is (fx, fz, τ) with τ = (p − c)_x f_z − (p − c)_z f_x about c.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike


def rotation(theta: ArrayLike) -> np.ndarray:
    """(..., 2, 2) rotation matrices for angles θ (rad)."""
    theta = np.asarray(theta, dtype=float)
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def to_world(pose: ArrayLike, points_body: ArrayLike) -> np.ndarray:
    """World coordinates (..., N, 2) of body-frame points (..., N, 2), pose (..., 3) = x, z, θ."""
    pose = np.asarray(pose, dtype=float)
    pts = np.asarray(points_body, dtype=float)
    return np.einsum("...ij,...nj->...ni", rotation(pose[..., 2]), pts) + pose[..., None, :2]


def contact_jacobian(point: ArrayLike, ref: ArrayLike, angle: ArrayLike = 0.0) -> np.ndarray:
    """(..., 3, 2) map from a contact-frame force (tangential, normal) at ``point`` (..., 2)
    to the planar wrench (fx, fz, τ) about ``ref`` (..., 2).

    The contact frame is rotated by ``angle`` (rad) from the world: tangential
    (cos a, sin a), normal (−sin a, cos a). Ground contacts use angle 0 (t = x, n = z);
    with angle 0 the same matrix maps a world-frame force (e.g. the tool force).
    """
    r = np.asarray(point, dtype=float) - np.asarray(ref, dtype=float)
    a = np.asarray(angle, dtype=float)
    t = np.stack([np.cos(a), np.sin(a)], -1)
    n = np.stack([-np.sin(a), np.cos(a)], -1)
    t, n = np.broadcast_arrays(t, n, r)[:2]

    def col(d: np.ndarray) -> np.ndarray:
        return np.stack([d[..., 0], d[..., 1], r[..., 0] * d[..., 1] - r[..., 1] * d[..., 0]], -1)

    return np.stack([col(t), col(n)], -1)


def gravity_wrench(mass: ArrayLike, gravity: ArrayLike = 9.81) -> np.ndarray:
    """(..., 3) wrench of gravity about the CoM: (0, −m g, 0)."""
    mg = np.asarray(mass, dtype=float) * np.asarray(gravity, dtype=float)
    return np.stack([np.zeros_like(mg), -mg, np.zeros_like(mg)], -1)


def wrench_residual(
    com: ArrayLike,
    mass: ArrayLike,
    tool_point: ArrayLike,
    tool_force: ArrayLike,
    contact_points: ArrayLike,
    contact_forces: ArrayLike,
    gravity: ArrayLike = 9.81,
) -> np.ndarray:
    """(..., 3) net wrench about the CoM: gravity + tool + Σ contact forces (0 at balance).

    Shapes: com, tool_point, tool_force (..., 2); contact_points, contact_forces (..., K, 2)
    (padded contacts must carry zero force).
    """
    com = np.asarray(com, dtype=float)
    j_tool = contact_jacobian(tool_point, com)
    j_c = contact_jacobian(contact_points, np.asarray(com)[..., None, :])
    w = gravity_wrench(mass, gravity) + np.einsum("...ij,...j->...i", j_tool, tool_force)
    return w + np.einsum("...kij,...kj->...i", j_c, np.asarray(contact_forces, dtype=float))
