"""Planar frames: poses are (x, z, θ) in the world x–z plane, θ counter-clockwise seen with x
right and z up, so a rotation acts on (x, z) as [[cos θ, -sin θ], [sin θ, cos θ]].
All functions broadcast over leading dimensions."""

from __future__ import annotations

import numpy as np


def rot(theta: np.ndarray | float) -> np.ndarray:
    """Rotation matrices, shape (..., 2, 2)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (..., n, 2) in the frame of `pose` (..., 3) → world (..., n, 2)."""
    pose = np.asarray(pose)
    return np.einsum("...ij,...nj->...ni", rot(pose[..., 2]), points) + pose[..., None, :2]


def inverse_transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """World points (..., n, 2) → frame of `pose` (..., 3)."""
    pose = np.asarray(pose)
    return np.einsum("...ji,...nj->...ni", rot(pose[..., 2]), points - pose[..., None, :2])


def rotate_vectors(theta: np.ndarray | float, vectors: np.ndarray) -> np.ndarray:
    """Rotate vectors (..., n, 2) by θ (...)."""
    return np.einsum("...ij,...nj->...ni", rot(theta), vectors)


def wrap_angle(theta: np.ndarray | float) -> np.ndarray:
    """Angle(s) wrapped to [-π, π)."""
    return (np.asarray(theta) + np.pi) % (2 * np.pi) - np.pi


def relative_pose(reference: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """`pose` expressed in the frame of `reference`; both (..., 3)."""
    reference, pose = np.asarray(reference), np.asarray(pose)
    xy = inverse_transform_points(reference, pose[..., None, :2])[..., 0, :]
    return np.concatenate([xy, wrap_angle(pose[..., 2:] - reference[..., 2:])], -1)


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose b (in frame a) composed onto a: world pose of b; both (..., 3)."""
    a, b = np.asarray(a), np.asarray(b)
    xy = transform_points(a, b[..., None, :2])[..., 0, :]
    return np.concatenate([xy, wrap_angle(a[..., 2:] + b[..., 2:])], -1)


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3D cross products of vectors (..., 3), by the same products and differences as
    `np.cross` (bitwise the same results) without its per-call overhead on small arrays."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


def cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Planar cross product a_x b_z − a_z b_x over the last axis."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def ee_frame_labels(steps: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The learned quantities in the gripper (end-effector) frame, from one episode's T+1
    step arrays. Per step t, in the gripper frame at t:
        block_pose_ee (T+1, 3): block CoM pose relative to the gripper.
        tool_point_ee (T+1, 2), tool_force_ee (T+1, 2): tool contact point and force.
        env_force_ee (T+1, V, 2): ground forces per vertex.
        gravity_ee (T+1, 2): unit gravity direction (0, −1) rotated into the frame.
        tool_cloud_ee (T+1, N, 3): cloud with x, z in the gripper frame, y unchanged.
    Per transition t → t+1 (T of them), in the gripper frame at t:
        block_delta_ee (T, 3): (Δx, Δz) of the block CoM rotated into the frame, and Δθ.
        action_ee (T, 3): the commanded gripper delta rotated likewise.
    """
    ee = steps["ee_pose"]
    th = ee[:, 2]

    def vec(v: np.ndarray, angle: np.ndarray) -> np.ndarray:
        return rotate_vectors(-angle, v[:, None, :])[:, 0]

    bp = steps["block_pose"]
    delta = np.concatenate(
        [vec(bp[1:, :2] - bp[:-1, :2], th[:-1]), wrap_angle(bp[1:, 2:] - bp[:-1, 2:])], -1
    )
    act = steps["action"][:-1]
    cloud = steps["tool_cloud"].astype(np.float64)
    cloud_xz = inverse_transform_points(ee, cloud[..., [0, 2]])
    return {
        "block_pose_ee": relative_pose(ee, bp),
        "tool_point_ee": inverse_transform_points(ee, steps["tool_point"][:, None])[:, 0],
        "tool_force_ee": vec(steps["tool_force"], th),
        "env_force_ee": rotate_vectors(-th, steps["env_force"]),
        "gravity_ee": vec(np.tile([0.0, -1.0], (len(th), 1)), th),
        "tool_cloud_ee": np.stack([cloud_xz[..., 0], cloud[..., 1], cloud_xz[..., 1]], -1),
        "block_delta_ee": delta,
        "action_ee": np.concatenate([vec(act[:, :2], th[:-1]), act[:, 2:]], -1),
    }
