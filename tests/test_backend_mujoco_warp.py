"""MuJoCo Warp (`sim.mujoco.engine = "warp"`), run on Warp's CPU device: it agrees with MuJoCo C
on identical episodes, emits valid labels that balance the block at rest, rejects a diverging
world alone, gives an episode the same labels in any world, and is chosen by the one
registry. Tiny worlds keep the CPU device fast once its kernels are cached (`WARP_CACHE_PATH`;
the first run compiles for about a minute)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

pytest.importorskip("mujoco_warp", reason="MuJoCo Warp needs `mujoco-warp` (drc[mujoco-gpu])")

from sims.backends.base import make_backend
from sims.camera import Camera
from sims.config import ConfigError, load_generation_config
from sims.episode import run_batch
from sims.scene import sample_episode
from sims.schema import STEP_FIELD_NAMES, validate_steps

STEPS = 4
BASE = {
    "tool.cells": 2,
    "policy.settle_time": 0.1,
    "policy.max_steps": STEPS,
    "sim.mujoco.solver": "CG",  # MuJoCo Warp's solver, so both engines solve the same problem
    "sim.mujoco.worlds": 2,
    "camera.points": 32,
    "camera.width": 48,
    "camera.height": 36,
}
# MuJoCo C against itself with only the gripper's compiled pose changed (a 1e-16 m difference,
# `COMPILED_GRIPPER_POSE`) differs on these episodes by up to 0.09 mm, 0.045 N (tool) and
# 0.11 N (one vertex) within 4 control steps: the contacts amplify rounding. MuJoCo Warp
# (float32) measured 0.076 mm, 0.030 N and 0.050 N; the bounds leave 2–4× for other CPUs.
SETTLED_POSE_ATOL = 1e-5  # m, after settling: no contact dynamics yet (measured < 1e-7)
SETTLED_ENV_ATOL = 0.01  # N per vertex (measured 9e-4)
POSE_ATOL = 3e-4  # m, block x and z
ANGLE_ATOL = np.deg2rad(0.2)
WRENCH_ATOL = 0.1  # N, tool force
ENV_ATOL = 0.2  # N, ground force per vertex
REST_WEIGHT_REL = 0.02  # Σ env fz vs m g after settling (as tests/test_backends.py)


def _cfg(engine: str, overrides: dict | None = None):
    return load_generation_config(None, {**BASE, "sim.mujoco.engine": engine, **(overrides or {})})


@pytest.fixture(scope="module")
def warp_backend():
    backend = make_backend(_cfg("warp"))
    yield backend
    backend.close()


def _rollout(backend, specs):
    states = [backend.reset(specs)]
    for t in range(STEPS):
        actions = np.stack([s.actions[t] for s in specs])
        states.append(backend.step(actions, np.ones(len(specs), bool)))
    return states


def test_warp_engine_matches_mujoco_c_on_identical_episodes(warp_backend):
    cfg = _cfg("c")
    specs = [sample_episode(cfg, i) for i in range(2)]  # a rectangle push and a pivot
    c_backend = make_backend(cfg)
    try:
        c_states = _rollout(c_backend, specs)
    finally:
        c_backend.close()
    w_states = _rollout(warp_backend, specs)
    c0, w0 = c_states[0], w_states[0]
    np.testing.assert_allclose(w0.block_pose, c0.block_pose, rtol=0, atol=SETTLED_POSE_ATOL)
    np.testing.assert_allclose(w0.env_force, c0.env_force, rtol=0, atol=SETTLED_ENV_ATOL)
    touched = False
    for c, w in zip(c_states, w_states, strict=True):
        assert all(f is None for f in w.failure), w.failure
        np.testing.assert_allclose(w.block_pose[:, :2], c.block_pose[:, :2], rtol=0, atol=POSE_ATOL)
        np.testing.assert_allclose(w.block_pose[:, 2], c.block_pose[:, 2], rtol=0, atol=ANGLE_ATOL)
        np.testing.assert_allclose(w.tool_wrench[:, :2], c.tool_wrench[:, :2], atol=WRENCH_ATOL)
        np.testing.assert_allclose(w.env_force, c.env_force, rtol=0, atol=ENV_ATOL)
        np.testing.assert_array_equal(w.ee_pose, c.ee_pose)
        touched |= bool(w.tool_in_contact.any())
    assert touched, "the episodes never loaded the block"
    np.testing.assert_allclose(
        w_states[-1].tool_surface_vertices, c_states[-1].tool_surface_vertices, atol=POSE_ATOL
    )


def test_labels_are_valid_and_balance_at_rest(warp_backend):
    """The shared driver records schema-valid episodes; after settling the ground carries the
    block's weight; the device surface is the host one, and can stay on the device."""
    import warp as wp

    cfg = _cfg("warp")
    specs = [sample_episode(cfg, i) for i in (2, 3)]  # a triangle push and pivot
    results = run_batch(warp_backend, specs, Camera(cfg.camera), cfg)
    for spec, r in zip(specs, results, strict=True):
        assert r.status == "ok", r.reason
        validate_steps(r.steps, spec.num_vertices, cfg.camera.points)
        assert r.metadata["backend"] == "mujoco"
    state = warp_backend.reset(specs)
    for i, spec in enumerate(specs):
        weight = spec.mass * spec.gravity
        assert state.env_force[i, :, 1].sum() == pytest.approx(weight, rel=REST_WEIGHT_REL)
    surf = warp_backend.surface_device()
    assert surf.dtype == wp.vec3 and surf.shape == state.tool_surface_vertices.shape[:2]
    np.testing.assert_allclose(surf.numpy(), state.tool_surface_vertices, rtol=0, atol=1e-7)
    warp_backend.host_surfaces = False
    try:
        quiet = warp_backend.step(np.zeros((2, 3)), np.ones(2, bool))
    finally:
        warp_backend.host_surfaces = True
    assert quiet.tool_surface_vertices.shape == state.tool_surface_vertices.shape
    assert not quiet.tool_surface_vertices.any()
    assert np.abs(surf.numpy()).max() > 0
    t = warp_backend.timings()
    assert t["substeps"] > 0 and {"build", "solver", "readback", "labels"} <= t.keys()


@pytest.mark.parametrize(
    "blowup",
    [
        pytest.param((float("nan"), 0.0, 0.0), id="nan-action"),
        pytest.param((0.3, 0.0, 0.0), id="tool-thrown-through-block"),
    ],
)
def test_a_diverging_world_is_rejected_alone(warp_backend, blowup):
    cfg = _cfg("warp")
    specs = [sample_episode(cfg, i) for i in range(2)]
    actions = specs[1].actions.copy()
    actions[1] = blowup
    specs[1] = dataclasses.replace(specs[1], actions=actions)
    results = run_batch(warp_backend, specs, Camera(cfg.camera), cfg)
    assert [r.status for r in results] == ["ok", "rejected"], [r.reason for r in results]
    assert results[1].reason and "never touched" not in results[1].reason
    if np.isnan(blowup[0]):
        assert "non-finite" in results[1].reason
    alone = run_batch(warp_backend, specs[:1], Camera(cfg.camera), cfg)[0]
    np.testing.assert_allclose(results[0].steps["block_pose"], alone.steps["block_pose"], atol=1e-6)


def test_an_episode_has_bitwise_its_labels_alone_in_any_world(warp_backend):
    """World 1 runs its episode as world 0 would, bit for bit: the flex–mesh collider sees
    each world's own block faces (`mujoco_warp._model_wide_polygon_ids`). MuJoCo Warp 4.0.0
    alone gave world 1 the first world's faces (here 4 µm and 0.017 N off the episode alone),
    and the last world's face lookups read past the mesh vertices into whatever memory
    followed, so the stream executor's data differed from run to run."""
    cfg = _cfg("warp")
    first, other = sample_episode(cfg, 0), sample_episode(cfg, 2)  # a rectangle, a triangle
    batched = run_batch(warp_backend, [first, other], None, cfg)[1]
    alone = run_batch(warp_backend, [other], None, cfg)[0]
    assert batched.status == alone.status == "ok", (batched.reason, alone.reason)
    assert batched.steps["tool_in_contact"].any(), "the tool never touched the block"
    for name in STEP_FIELD_NAMES:
        np.testing.assert_array_equal(batched.steps[name], alone.steps[name], err_msg=name)


def test_the_registry_picks_the_engine_and_refuses_what_it_cannot_run():
    from sims.backends.base import config_backend_class
    from sims.backends.mujoco_flex import MujocoBackend
    from sims.backends.mujoco_warp import MujocoWarpBackend

    assert config_backend_class(_cfg("warp")) is MujocoWarpBackend
    assert config_backend_class(_cfg("auto")) is MujocoBackend  # cpu: MuJoCo C
    cuda = load_generation_config(None, {"sim.device": "cuda"})
    assert config_backend_class(cuda) is MujocoWarpBackend
    with pytest.raises(ConfigError, match=r"sim\.mujoco\.engine = 'c' runs on the CPU only"):
        load_generation_config(None, {"sim.device": "cuda", "sim.mujoco.engine": "c"})
    for dof in ("full", "quadratic"):
        with pytest.raises(
            ConfigError, match=r"sim\.mujoco\.tool_dof.*allowed value is 'trilinear'"
        ):
            _cfg("warp", {"sim.mujoco.tool_dof": dof})
    assert "mujoco-warp" in MujocoWarpBackend.versions()
