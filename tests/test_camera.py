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
