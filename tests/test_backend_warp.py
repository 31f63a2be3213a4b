"""Warp-specific checks: the tool's mass and grip as `sims.tool` describes them, the device
label reductions against the shared host label code, an episode alone vs inside a batch,
and a diverging world rejected alone. The physics shared with every backend is in
tests/test_backends.py."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

pytest.importorskip("warp", reason="the Warp backend needs `warp-lang` (pip install 'drc[warp]')")
pytest.importorskip("newton", reason="the Warp backend needs `newton` (pip install 'drc[warp]')")

from sims.backends.warp_fem import HELD_PARTICLE_MASS, WarpFemBackend, prism_mesh
from sims.camera import Camera
from sims.episode import run_batch
from sims.labels import group_by_vertex, wrench_about
from sims.scene import sample_episode

BATCH_POSE_ATOL = 1e-7
"""m, rad: an episode's poses alone vs in a batch. Worlds share no state, each world gets the
same particle colouring (Gauss–Seidel order) whatever the batch, and Warp's CPU kernels run
serially, so on CPU the results are bitwise equal; the tolerance only admits float32
reordering (GPU atomics reorder the per-world force sums at the 1e-7 relative level)."""
BATCH_FORCE_ATOL = 1e-5
"""N, N·m: the same for forces and moments (float32 solver forces of a few newtons)."""
BATCH_CLOUD_ATOL = 1e-6  # m: the tool cloud (float32)
MOON_GRAVITY = 1.62  # m/s²: a gravity far from the default 9.81
SETTLED_WEIGHT_REL = 0.01
"""|Σ ground normal force − m·g| / m·g of a block settled at rest: within 2e-4 at 1 cell on
CPU; a world simulated with another episode's gravity is off by the ratio of the two (6×)."""


@pytest.fixture(scope="module")
def cfg3(tiny_config):
    return tiny_config("warp", {"sim.warp.worlds": 3, "policy.max_steps": 5, "tool.cells": 3})


@pytest.fixture(scope="module")
def backend3(cfg3, backend_for):
    return backend_for(cfg3)


def test_tool_mass_grip_and_prism():
    from sims.config import load_generation_config

    for cells in (1, 2, 3, 4):
        cfg = load_generation_config(None, {"sim.backend": "warp", "tool.cells": cells})
        spec = sample_episode(cfg, 0)
        tool = WarpFemBackend(cfg)._tool(spec)
        desc = spec.tool
        assert tool.mass == pytest.approx(desc.density * desc.size**3, rel=1e-6)
        assert len(tool.local) == (cells + 1) ** 3 and len(tool.tets) == 6 * cells**3
        np.testing.assert_array_equal(tool.pinned, desc.held)  # the one grip of sims.tool
        mass = np.asarray(tool.builder.particle_mass)
        # held particles are heavy, driven along the grip by VBD itself (HELD_PARTICLE_MASS)
        np.testing.assert_array_equal(mass[tool.pinned], HELD_PARTICLE_MASS)
        np.testing.assert_allclose(mass[~tool.pinned], desc.node_mass[~desc.held], rtol=1e-6)
    pts, tris = prism_mesh(spec.vertices, spec.depth)
    a, b, c = (pts[tris[:, i]] for i in range(3))
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6
    x, z = spec.vertices.T
    area = 0.5 * np.sum(x * np.roll(z, -1) - np.roll(x, -1) * z)  # counter-clockwise: > 0
    assert volume == pytest.approx(area * spec.depth)  # closed and outward


def test_device_reductions_match_the_shared_label_code(cfg3, backend3):
    """One substep's per-world ground forces and tool wrench, reduced on the device, equal
    sims.labels applied on the host to the solver's raw contact records."""
    specs = [sample_episode(cfg3, i) for i in range(3)]
    backend3.reset(specs)
    for t in range(3):  # bring the tools into contact
        backend3.step(np.stack([s.actions[t] for s in specs]), np.ones(3, bool))
    b = backend3._b
    b.counter.assign(np.array([0, 1], np.int32))
    for arr in (b.w.env, b.w.tool_acc, b.w.pen):
        arr.zero_()
    b._substep()
    c, m = b.contacts, b.model
    f = b.obs.contact_f.numpy()
    body_q = b.s0.body_q.numpy()
    shape_body = m.shape_body.numpy()
    env_dev, tool_dev = b.w.env.numpy(), b.w.tool_acc.numpy()
    nr, ns = int(c.rigid_contact_count.numpy()[0]), int(c.soft_contact_count.numpy()[0])
    s0, s1 = c.rigid_contact_shape0.numpy()[:nr], c.rigid_contact_shape1.numpy()[:nr]
    p0 = c.rigid_contact_point0.numpy()[:nr]
    p1 = c.rigid_contact_point1.numpy()[:nr]
    soft_shape = c.soft_contact_shape.numpy()[:ns]
    soft_pos = c.soft_contact_body_pos.numpy()[:ns]
    soft_f = f[c.rigid_contact_max : c.rigid_contact_max + ns]
    touched = 0
    for w, spec in enumerate(specs):
        q = body_q[b.world_body[w]]
        pose = np.array([q[0], q[2], np.arctan2(*_rotate_x(q[3:])[[2, 0]])])
        ground, block_ground = 3 * w, 3 * w + 1  # per world: ground, block↔ground, block↔tool
        first = (s0 == block_ground) & (s1 == ground)  # contact_f: the force on shape 0's body
        second = (s1 == block_ground) & (s0 == ground)
        pts = np.array([_apply(q, p) for p in np.concatenate([p0[first], p1[second]])]).reshape(
            -1, 3
        )[:, [0, 2]]
        forces = np.concatenate([f[:nr][first], -f[:nr][second]])[:, [0, 2]]
        env, _ = group_by_vertex(pts, forces, spec.vertices_world(pose))
        np.testing.assert_allclose(env_dev[w, : spec.num_vertices], env, rtol=1e-6, atol=1e-7)
        assert env[:, 1].sum() > 0.5 * spec.mass * spec.gravity
        tool = soft_shape == 3 * w + 2
        tpts = np.array([_apply(q, p) for p in soft_pos[tool]]).reshape(-1, 3)[:, [0, 2]]
        wrench = wrench_about(tpts, soft_f[tool][:, [0, 2]], pose[:2])
        np.testing.assert_allclose(tool_dev[w, :3], wrench, rtol=1e-6, atol=1e-7)
        touched += np.linalg.norm(wrench[:2]) > 0.05
        assert shape_body[block_ground] == b.world_body[w]
    assert touched >= 2


def _rotate_x(quat: np.ndarray) -> np.ndarray:
    """The body x axis of an (x, y, z, w) quaternion."""
    x, y, z, w = quat
    return np.array([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)])


def _apply(transform: np.ndarray, p: np.ndarray) -> np.ndarray:
    x, y, z, w = transform[3:]
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    return r @ p + transform[:3]


def _assert_same_labels(a, b) -> None:
    assert a.status == b.status == "ok", (a.reason, b.reason)
    assert a.steps.keys() == b.steps.keys()
    for key, x in a.steps.items():
        y = b.steps[key]
        if x.dtype == bool:
            np.testing.assert_array_equal(x, y, err_msg=key)
            continue
        atol = {
            "block_pose": BATCH_POSE_ATOL,
            "ee_pose": BATCH_POSE_ATOL,
            "time": 0.0,
            "action": 0.0,
            "tool_point": BATCH_POSE_ATOL,
            "tool_cloud": BATCH_CLOUD_ATOL,
        }.get(key, BATCH_FORCE_ATOL)
        np.testing.assert_allclose(x, y, rtol=0, atol=atol, err_msg=key)


def test_batched_episode_equals_the_episode_alone(cfg3, backend3):
    """A push, a pivot and another shape advance together; each equals its run alone."""
    camera = Camera(cfg3.camera)
    specs = [sample_episode(cfg3, i) for i in (0, 1, 2)]
    assert len({(s.primitive, s.shape) for s in specs}) == 3
    batch = run_batch(backend3, specs, camera, cfg3)
    for spec, together in zip(specs, batch, strict=True):
        alone = run_batch(backend3, [spec], camera, cfg3)[0]
        _assert_same_labels(together, alone)
        assert together.steps["tool_in_contact"].any()


@pytest.mark.parametrize(
    "blowup",
    [(0.3, 0.0, 0.0), (float("nan"), 0.0, 0.0)],
    ids=["thrown-through-block", "nan-action"],
)
def test_diverging_world_is_rejected_alone(cfg3, backend3, blowup):
    """World 1 is commanded through the block (or given NaN): it is rejected with its reason;
    the others finish, labelled exactly as in a batch without it."""
    camera = Camera(cfg3.camera)
    specs = [sample_episode(cfg3, i) for i in (0, 1, 2)]
    clean = run_batch(backend3, specs, camera, cfg3)
    actions = specs[1].actions.copy()
    actions[1] = blowup
    bad = [specs[0], dataclasses.replace(specs[1], actions=actions), specs[2]]
    results = run_batch(backend3, bad, camera, cfg3)
    assert results[1].status == "rejected" and results[1].steps is None
    assert results[1].reason.startswith("warp:") or "penetration" in results[1].reason
    for w in (0, 2):
        _assert_same_labels(results[w], clean[w])


def test_each_world_has_its_own_episodes_gravity(tiny_config):
    """The tool template is built once per tool and serves episodes of any gravity: after a
    batch at 9.81 m/s², a batch at the Moon's and a mixed one give each world its episode's
    gravity (in the model, and as the settled block's weight on the ground)."""
    cfg = tiny_config("warp", {"tool.cells": 1, "sim.warp.worlds": 2})
    backend = WarpFemBackend(cfg)
    try:
        earth = sample_episode(cfg, 0)
        moon = dataclasses.replace(earth, gravity=MOON_GRAVITY)
        for specs in ([earth], [moon], [moon, earth]):
            start = backend.reset(specs)
            world_gravity = backend._b.model.gravity.numpy()[: len(specs)]
            want = np.array([[0.0, 0.0, -s.gravity] for s in specs], np.float32)
            np.testing.assert_array_equal(world_gravity, want)
            for w, spec in enumerate(specs):
                weight = start.env_force[w, :, 1].sum()
                assert weight == pytest.approx(spec.mass * spec.gravity, rel=SETTLED_WEIGHT_REL)
    finally:
        backend.close()
