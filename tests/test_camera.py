"""The shared camera on an analytic scene: an axis-aligned cube."""

import numpy as np
import pytest

from sims.camera import Camera, CameraMissError, box_surface
from sims.config import CameraConfig

SURFACE_TOL = 1e-9  # hits lie on the cube's faces up to round-off (no noise)


def test_hits_lie_on_visible_faces_and_cloud_has_fixed_size():
    cfg = CameraConfig(noise_std=0.0, points=128)
    cam = Camera(cfg)
    centre, a = np.array([-0.04, 0.0, 0.05]), 0.046
    v, f = box_surface(centre, a, cells=2)
    hits = cam.depth_hits(v, f)
    local = np.abs(hits - centre)
    assert np.all(local <= a / 2 + SURFACE_TOL)
    assert np.all(np.isclose(local.max(1), a / 2, atol=SURFACE_TOL))  # on the surface
    # Seen from -y, -x, +z: only the faces turned towards the camera are hit.
    d = hits - centre
    on_face = np.isclose(np.abs(d), a / 2, atol=SURFACE_TOL)
    assert not np.any(on_face[:, 1] & (d[:, 1] > 0))
    assert not np.any(on_face[:, 0] & (d[:, 0] > 0))
    cloud = cam.capture(v, f, np.random.default_rng(0))
    assert cloud.shape == (128, 3) and cloud.dtype == np.float32


def test_noise_and_determinism():
    cam = Camera(CameraConfig(noise_std=1e-3))
    v, f = box_surface([-0.04, 0.0, 0.05], 0.046)
    a = cam.capture(v, f, np.random.default_rng(5))
    b = cam.capture(v, f, np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)
    clean = Camera(CameraConfig(noise_std=0.0)).capture(v, f, np.random.default_rng(5))
    assert np.std(a - clean) == pytest.approx(1e-3, rel=0.2)


def test_a_tool_out_of_view_is_reported():
    cam = Camera(CameraConfig())
    v, f = box_surface([0.0, -1.0, 0.05], 0.046)  # behind the camera
    with pytest.raises(CameraMissError):
        cam.capture(v, f, np.random.default_rng(0))


def _every_ray_against_every_triangle(cam, vertices, triangles):
    """Reference ray cast: each pixel ray of the surface's box against every front-facing
    triangle (Möller–Trumbore), nearest hit per ray, in pixel order."""
    from sims.camera import RAY_EPS

    c = cam.cfg
    u, v = cam._project(vertices)
    u0, u1 = np.clip([np.floor(u.min()), np.ceil(u.max())], 0, c.width).astype(int)
    v0, v1 = np.clip([np.floor(v.min()), np.ceil(v.max())], 0, c.height).astype(int)
    dirs = cam._pixel_rays((u0, u1, v0, v1))
    a, b, cc = (vertices[triangles[:, i]] for i in range(3))
    front = np.einsum("mk,mk->m", np.cross(b - a, cc - a), a - cam.origin) < 0
    a, b, cc = a[front], b[front], cc[front]
    e1, e2 = b - a, cc - a
    p = np.cross(dirs[:, None, :], e2[None])
    det = np.einsum("rmk,mk->rm", p, e1)
    ok = np.abs(det) > RAY_EPS
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = cam.origin - a
    uu = np.einsum("rmk,mk->rm", p, s) * inv
    q = np.cross(s, e1)
    vv = np.einsum("rk,mk->rm", dirs, q) * inv
    t = np.einsum("mk,mk->m", q, e2)[None] * inv
    t = np.where(ok & (uu >= 0) & (vv >= 0) & (uu + vv <= 1) & (t > 0), t, np.inf)
    tmin = t.min(1)
    seen = np.isfinite(tmin)
    return cam.origin + dirs[seen] * tmin[seen, None]


def test_pruned_ray_cast_equals_every_ray_against_every_triangle():
    """The camera tests each ray only against triangles whose projected box holds its pixel;
    on deformed, rotated tools that gives the very hits (same count, same order, same
    values) of testing every ray against every triangle."""
    from sims.tool import Tool, gripper_to_world

    cam = Camera(CameraConfig())
    tool = Tool(0.046, 3, 1.1e4, 0.1, 30.0, 0.046)
    rng = np.random.default_rng(3)
    for _ in range(40):
        pose = np.array([rng.uniform(-0.12, 0.0), rng.uniform(0.05, 0.15), rng.uniform(0, 3.1)])
        surface = gripper_to_world(pose, tool.nodes)[tool.surface_nodes]
        surface += rng.normal(0.0, 2e-3, surface.shape)  # a deformed tool
        want = _every_ray_against_every_triangle(cam, surface, tool.surface_triangles)
        got = cam.depth_hits(surface, tool.surface_triangles)
        assert len(want) > 50
        np.testing.assert_array_equal(got, want)
