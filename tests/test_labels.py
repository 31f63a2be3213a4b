"""Label conventions shared by every backend, checked on analytic cases."""

import numpy as np

from sims.frames import ee_frame_labels, relative_pose, rot, transform_points
from sims.labels import balance_residual, group_by_vertex, point_on_line_of_action, wrench_about

EXACT = 1e-12  # closed-form identities: only round-off


def test_group_by_vertex_sums_depth_pairs_onto_their_corner():
    verts = np.array([[0.0, 0.0], [0.1, 0.0], [0.1, 0.1], [0.0, 0.1]])
    points = np.array([[0.0005, 0.0], [-0.0003, 0.0], [0.1, 0.0], [0.0999, 0.0]])
    forces = np.array([[0.1, 1.0], [0.2, 2.0], [0.0, 0.5], [0.0, 0.5]])
    per_vertex, contact = group_by_vertex(points, forces, verts)
    np.testing.assert_allclose(per_vertex, [[0.3, 3.0], [0.0, 1.0], [0, 0], [0, 0]], atol=EXACT)
    assert contact.tolist() == [True, True, False, False]


def test_tool_point_reproduces_the_wrench():
    rng = np.random.default_rng(0)
    com = np.array([0.02, 0.05])
    for _ in range(100):
        pts = rng.uniform(-0.05, 0.05, (6, 2))
        f = rng.normal(size=(6, 2))
        w = wrench_about(pts, f, com)
        p = point_on_line_of_action(w, com, pts.mean(0))
        np.testing.assert_allclose(wrench_about(p[None], w[None, :2], com), w, atol=EXACT)


def test_static_block_on_two_corners_balances():
    m, g = 0.4, 9.81
    verts = np.array([[-0.04, 0.0], [0.04, 0.0], [0.04, 0.1], [-0.04, 0.1]])
    env = np.zeros((4, 2))
    env[:2, 1] = m * g / 2
    res = balance_residual(m, g, np.array([0.0, 0.05, 0.0]), np.zeros(3), verts, env)
    np.testing.assert_allclose(res, 0.0, atol=EXACT)


def test_gripper_frame_labels_are_invariant_to_a_world_transform():
    rng = np.random.default_rng(1)
    n = 5
    steps = {
        "ee_pose": np.c_[rng.normal(size=(n, 2)) * 0.01, rng.normal(size=n) * 0.1],
        "block_pose": np.c_[rng.normal(size=(n, 2)) * 0.01, rng.normal(size=n) * 0.1],
        "tool_point": rng.normal(size=(n, 2)) * 0.01,
        "tool_force": rng.normal(size=(n, 2)),
        "env_force": rng.normal(size=(n, 5, 2)),
        "action": rng.normal(size=(n, 3)) * 0.001,
        "tool_cloud": rng.normal(size=(n, 8, 3)).astype(np.float32) * 0.01,
    }
    g = np.array([0.3, -0.2, 0.7])  # a rotation about y and a translation in x–z

    def move(s):
        out = dict(s)
        out["ee_pose"] = np.c_[transform_points(g, s["ee_pose"][:, :2]), s["ee_pose"][:, 2] + g[2]]
        out["block_pose"] = np.c_[
            transform_points(g, s["block_pose"][:, :2]), s["block_pose"][:, 2] + g[2]
        ]
        out["tool_point"] = transform_points(g, s["tool_point"])
        out["tool_force"] = s["tool_force"] @ rot(g[2]).T
        out["env_force"] = s["env_force"] @ rot(g[2]).T
        out["action"] = np.c_[s["action"][:, :2] @ rot(g[2]).T, s["action"][:, 2]]
        c = s["tool_cloud"].astype(np.float64)
        xz = transform_points(g, c[..., [0, 2]])
        out["tool_cloud"] = np.stack([xz[..., 0], c[..., 1], xz[..., 1]], -1)
        return out

    a, b = ee_frame_labels(steps), ee_frame_labels(move(steps))
    for k in a:
        if k == "gravity_ee":
            continue  # gravity is fixed in the world: it is the one input that changes
        np.testing.assert_allclose(a[k], b[k], atol=1e-6, err_msg=k)  # float32 cloud
    np.testing.assert_allclose(relative_pose(steps["ee_pose"], steps["ee_pose"]), 0.0, atol=EXACT)
