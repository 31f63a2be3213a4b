"""The device camera (sims.camera_device) against the host camera on identical surfaces, and
the `stream` executor that uses it against the local executor on the same episodes."""

from __future__ import annotations

import numpy as np
import pytest

from sims.camera import Camera
from sims.config import load_generation_config
from sims.scene import sample_episode
from sims.tool import gripper_to_world

wp = pytest.importorskip("warp", reason="the device camera needs warp-lang (drc[warp])")

HIT_TOL = 2e-6
"""m: float32 ray casting on the device vs float64 on the host at ~0.4 m range (float32
carries ~7 digits: 0.4 m × 1.2e-7 per operation, a few tens of operations)."""
NOISE_SIGMAS = 6.0
"""A noisy cloud point lies within this many noise σ (per axis) of a hit; 6σ per axis is
missed with probability ~1e-9 per coordinate."""


def _surfaces(n: int = 3) -> tuple[np.ndarray, np.ndarray, object]:
    """n deformed tool surfaces (n, S, 3) near the first episode's start pose, triangles."""
    cfg = load_generation_config(None, {})
    spec = sample_episode(cfg, 0)
    tool = spec.tool
    rng = np.random.default_rng(3)
    out = []
    for _ in range(n):
        pose = np.asarray(spec.ee_pose0) + rng.normal(0.0, [0.004, 0.004, 0.05])
        v = gripper_to_world(pose, tool.nodes[tool.surface_nodes])
        out.append(v + rng.normal(0.0, 4e-4, v.shape))  # a deformed, not a rigid, surface
    return np.stack(out), tool.surface_triangles, cfg


def test_device_hits_match_the_host_camera():
    from sims.camera_device import DeviceCamera

    surfaces, tris, cfg = _surfaces()
    cam = DeviceCamera(cfg.camera, tris, "cpu")
    hits = cam.depth_hits(wp.array(surfaces.astype(np.float32), dtype=wp.vec3, device="cpu"))
    host = Camera(cfg.camera)
    for w, surface in enumerate(surfaces):
        expected = host.depth_hits(surface, tris)
        assert len(hits[w]) == len(expected) > 100
        assert np.abs(hits[w] - expected).max() < HIT_TOL


def test_device_clouds_are_deterministic_noisy_hits_independent_of_the_batch():
    from sims.camera_device import DeviceCamera, cloud_seeds

    surfaces, tris, cfg = _surfaces()
    cam = DeviceCamera(cfg.camera, tris, "cpu")
    seeds = cloud_seeds(0, np.array([5, 6, 7]), np.array([0, 3, 9]))
    assert len(set(seeds.tolist())) == 3
    batch = wp.array(surfaces.astype(np.float32), dtype=wp.vec3, device="cpu")
    clouds, hits = cam.capture(batch, seeds)
    again, _ = cam.capture(batch, seeds)
    alone, _ = cam.capture(
        wp.array(surfaces[1:2].astype(np.float32), dtype=wp.vec3, device="cpu"), seeds[1:2]
    )
    assert clouds.shape == (3, cfg.camera.points, 3) and clouds.dtype == np.float32
    np.testing.assert_array_equal(clouds, again)
    np.testing.assert_array_equal(clouds[1], alone[0])
    host = Camera(cfg.camera)
    for w in range(3):
        truth = host.depth_hits(surfaces[w], tris)
        assert hits[w] == len(truth)
        nearest = np.abs(clouds[w][:, None, :] - truth[None]).max(-1).min(1)
        assert nearest.max() < NOISE_SIGMAS * cfg.camera.noise_std
        # drawn without replacement: as many distinct points as the cloud holds
        assert len(np.unique(clouds[w], axis=0)) == cfg.camera.points


def test_stream_executor_writes_the_local_executors_labels(tmp_path):
    """Same episodes, same batches of worlds: every label bitwise equal; clouds from the
    device camera; the dataset verifies like any other."""
    pytest.importorskip("newton", reason="the Warp backend needs newton (drc[warp])")
    from sims.generate import generate
    from sims.store import Dataset

    base = {
        "sim.backend": "warp",
        "sim.warp.worlds": 2,
        "generate.episodes": 3,
        "generate.episodes_per_shard": 2,
        "policy.max_steps": 3,
        "generate.workers": 1,
    }
    stream = load_generation_config(
        None, {**base, "generate.executor": "stream", "generate.out": str(tmp_path / "s")}
    )
    local = load_generation_config(None, {**base, "generate.out": str(tmp_path / "l")})
    info = generate(stream, progress=False)
    generate(local, progress=False)
    assert set(info["last_run"]["split_s"]) >= {"simulation", "camera", "writing"}
    a, b = list(Dataset(tmp_path / "s").episodes()), list(Dataset(tmp_path / "l").episodes())
    assert [e.metadata["index"] for e in a] == [e.metadata["index"] for e in b]
    assert a
    for ea, eb in zip(a, b, strict=True):
        for key, x in ea.steps.items():
            if key == "tool_cloud":
                assert x.shape == eb.steps[key].shape and np.all(np.isfinite(x))
            else:
                np.testing.assert_array_equal(x, eb.steps[key], err_msg=key)


def test_stream_executor_refuses_a_host_backend_and_writes_nothing(tmp_path):
    from sims.generate import generate

    cfg = load_generation_config(
        None,
        {
            "sim.backend": "mujoco",
            "generate.episodes": 2,
            "generate.executor": "stream",
            "generate.out": str(tmp_path / "d"),
        },
    )
    with pytest.raises(ValueError, match=r"executor = 'stream' needs a device backend"):
        generate(cfg, progress=False)
    assert not list((tmp_path / "d" / "data").glob("*.h5"))
