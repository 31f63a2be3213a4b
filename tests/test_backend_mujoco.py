"""MuJoCo-specific checks: the compiled model applies the right friction to each contact pair
and holds the grip of `sims.tool`. The physics shared with every backend is in
tests/test_backends.py."""

import numpy as np
import pytest

pytest.importorskip(
    "mujoco", reason="the MuJoCo backend needs `mujoco` (pip install 'drc[mujoco]')"
)

import mujoco

from sims.backends.mujoco_flex import MujocoFlexBackend
from sims.scene import sample_episode


def test_contact_pairs_use_the_specs_friction(tiny_config):
    cfg = tiny_config(
        "mujoco", {"policy.max_steps": 4, "tool.cells": 3, "sim.mujoco.tool_dof": "full"}
    )
    spec = sample_episode(cfg, 0)
    backend = MujocoFlexBackend(cfg)
    backend.reset([spec])
    for _ in range(3):
        backend.step(np.array([[0.002, 0.0, 0.0]]), np.array([True]))
    d = backend.data
    assert d.ncon > 0
    ground = backend.model.geom("ground").id
    pairs = {}
    for _ in range(50):  # a sliding block's ground contacts flicker from substep to substep
        for i in range(d.ncon):
            geom = tuple(int(x) for x in d.contact.geom[i])
            pairs[ground in geom] = d.contact.friction[i][0]
        if len(pairs) == 2:
            break
        mujoco.mj_step(backend.model, d)
    assert pairs[True] == pytest.approx(spec.mu_ground)  # ground–block
    assert pairs[False] == pytest.approx(spec.mu_tool)  # tool–block
    assert MujocoFlexBackend.versions()["mujoco"]
    m = backend.model
    assert m.nflexvert == 64  # 3 cells: 4³ nodes, the 16 of the top face held in the gripper
    assert int(np.sum(m.body_parentid == m.body("gripper").id)) == 16


def test_push_on_a_sloped_face_slides_the_block():
    """Regression: MuJoCo's soft friction let the ~50 mg flex nodes creep, so a tool pressed
    on a pentagon's sloped face slid up it (at impratio 1), rode over the apex and jammed the
    block (43 N, 1 mm of travel); Drake slid the block 49 mm. The default tool is needed."""
    from sims.config import GenerationConfig

    cfg = GenerationConfig()
    spec = next(
        s
        for s in (sample_episode(cfg, i) for i in range(30))
        if s.shape == "pentagon" and s.primitive == "push" and abs(s.ee_pose0[2]) > 0.5
    )
    backend = MujocoFlexBackend(cfg)
    start = backend.reset([spec]).world(0).block_pose
    forces, contact = [], []
    for action in spec.actions:
        r = backend.step(action[None], np.array([True])).world(0)
        forces.append(r.tool_wrench[:2])
        contact.append(r.tool_in_contact)
    forces = np.array(forces)
    assert backend.settings()["impratio"] == cfg.sim.mujoco.impratio
    assert all(contact[12:])  # the tool stays on the face
    assert r.block_pose[0] - start[0] > 0.035  # gripper travel 66 mm, Drake 49 mm
    assert np.abs(forces).max() < 5.0
    # sliding quasi-statically: the push balances ground friction under weight + the tool's push
    fx, fz = forces[-20:].mean(0)
    assert fx == pytest.approx(spec.mu_ground * (spec.mass * spec.gravity - fz), rel=0.1)


def _batched_cfg(tiny_config, worlds: int):
    return tiny_config(
        "mujoco",
        {"sim.mujoco.worlds": worlds, "sim.mujoco.tool_dof": "trilinear", "tool.cells": 3},
    )


def test_batched_worlds_give_each_episode_bitwise_its_labels_alone(tiny_config):
    """`sim.mujoco.worlds` runs episodes together on threads; each world is its own MuJoCo
    instance, so batching changes no label."""
    from sims.backends.base import make_backend
    from sims.camera import Camera
    from sims.episode import run_batch

    cfg = _batched_cfg(tiny_config, 3)
    specs = [sample_episode(cfg, i) for i in range(3)]
    backend, camera = make_backend(cfg), Camera(cfg.camera)
    try:
        together = run_batch(backend, specs, camera, cfg)
        for spec, batched in zip(specs, together, strict=True):
            alone = run_batch(backend, [spec], camera, cfg)[0]
            assert batched.status == alone.status == "ok"
            for key in alone.steps:
                np.testing.assert_array_equal(batched.steps[key], alone.steps[key], err_msg=key)
    finally:
        backend.close()


def test_a_failing_world_is_rejected_alone_in_a_batch(tiny_config):
    """A NaN action in one of three threaded worlds rejects that episode with its reason;
    the other two finish."""
    import dataclasses

    from sims.backends.base import make_backend
    from sims.camera import Camera
    from sims.episode import run_batch

    cfg = _batched_cfg(tiny_config, 3)
    specs = [sample_episode(cfg, i) for i in range(3)]
    actions = specs[1].actions.copy()
    actions[1] = np.nan
    specs[1] = dataclasses.replace(specs[1], actions=actions)
    backend = make_backend(cfg)
    try:
        results = run_batch(backend, specs, Camera(cfg.camera), cfg)
    finally:
        backend.close()
    assert [r.status for r in results] == ["ok", "rejected", "ok"]
    assert "non-finite" in results[1].reason or "NaN" in results[1].reason


def test_interpolated_tool_with_a_partial_grip_is_rejected_naming_the_fields(tiny_config):
    cfg = tiny_config(
        "mujoco", {"sim.mujoco.tool_dof": "trilinear", "tool.cells": 3, "tool.grip_width": 0.02}
    )
    state = MujocoFlexBackend(cfg).reset([sample_episode(cfg, 0)]).world(0)
    assert state.failure and "sim.mujoco.tool_dof" in state.failure
    assert "tool.grip_width" in state.failure


LABEL_TOL = dict(rtol=1e-9, atol=1e-12)
"""The period's labels from MuJoCo's sensors and from a per-substep loop over data.contact sum
the same contact forces in the same order: only round-off may differ."""


def _period_from_data_contact(backend, data, spec, nstep):
    """A control period the slow way: mj_step per substep on `data`, each substep's contacts
    read from data.contact and turned into labels by the shared per-substep code."""
    from sims.labels import CONTACT_FORCE_EPS, PeriodMean, group_by_vertex, wrench_about
    from sims.tool import penetration_depth

    m = backend.model
    block, ground = m.geom("block").id, m.geom("ground").id
    body = m.body("block").id
    want = PeriodMean(spec.num_vertices)
    f6 = np.zeros(6)
    for _ in range(nstep):
        mujoco.mj_step(m, data)
        com = data.xpos[body, [0, 2]]
        cos, sin = data.xmat[body, 0], data.xmat[body, 6]
        verts = spec.vertices @ np.array([[cos, sin], [-sin, cos]]) + com
        rows = [i for i in range(data.ncon) if block in data.contact.geom[i]]
        forces, points, on_ground, normal = [], [], [], []
        for i in rows:
            mujoco.mj_contactForce(m, data, i, f6)
            frame = data.contact.frame[i].reshape(3, 3)
            f = (frame.T @ f6[:3])[[0, 2]]
            if data.contact.geom[i][0] == block:
                f = -f  # the block's side of the contact
            forces.append(f)
            points.append(data.contact.pos[i][[0, 2]])
            on_ground.append(ground in data.contact.geom[i])
            normal.append(0.0 if on_ground[-1] else max(f6[0], 0.0))
        f, pos = np.reshape(forces, (-1, 2)), np.reshape(points, (-1, 2))
        g, w = np.array(on_ground, bool), np.array(normal)
        weight = float(w.sum())
        centroid = (w @ pos) / weight if weight > CONTACT_FORCE_EPS else None
        nodes = data.flexvert_xpos[backend.node_of]
        want.add(
            group_by_vertex(pos[g], f[g], verts)[0],
            wrench_about(pos[~g], f[~g], com),
            centroid,
            weight,
            penetration_depth(nodes, verts, spec.depth / 2),
        )
    return want.result()


@pytest.mark.parametrize("tool_dof", ["trilinear", "full"])
def test_period_labels_from_sensors_match_a_loop_over_data_contact(tiny_config, tool_dof):
    """A control period runs in C (mujoco.rollout) and its labels come from contact and frame
    sensors; they equal what a Python loop over data.contact per substep gives with the
    shared label code (`sims.labels`, `sims.tool.penetration_depth`), and the state after it
    is bitwise that of the loop."""
    import copy

    cfg = tiny_config("mujoco", {"tool.cells": 3, "sim.mujoco.tool_dof": tool_dof})
    spec = sample_episode(cfg, 1)  # a pivot: tool and ground contacts together
    backend = MujocoFlexBackend(cfg)
    backend.reset([spec])
    for t in range(3):
        backend.step(spec.actions[t][None], np.array([True]))
    backend._set_grip(backend.ee_pose, spec.actions[3] / cfg.policy.control_period)
    slow = copy.copy(backend.data)
    want = _period_from_data_contact(backend, slow, spec, backend.substeps)
    backend.acc.reset()
    backend._add_substeps(backend._advance(backend.substeps))
    got = backend.acc.result()
    assert got["tool_in_contact"] and got["vertex_contact"].any()
    for key, value in want.items():
        np.testing.assert_allclose(got[key], value, **LABEL_TOL, err_msg=key)
    np.testing.assert_array_equal(backend.data.qpos, slow.qpos)
    np.testing.assert_array_equal(backend.data.qvel, slow.qvel)


def test_more_contacts_than_sensor_slots_is_a_failure_not_a_silent_cut(tiny_config):
    import dataclasses

    from sims.backends import mujoco_flex

    cfg = tiny_config("mujoco", {"tool.cells": 3})
    spec = sample_episode(cfg, 1)
    backend = MujocoFlexBackend(cfg)
    backend.reset([spec])
    rows = backend._advance(2).copy()
    block = backend.sensors.block
    slots = (block.stop - block.start) // mujoco_flex.SLOT
    assert slots == mujoco_flex.block_contact_slots(backend.tool)
    rows[:, block.start] = slots + 1  # "found" of the all-block sensor
    with pytest.raises(mujoco_flex.SimulationFailure, match="CONTACTS_PER_FACE_NODE"):
        backend._add_substeps(rows)
    assert dataclasses.is_dataclass(backend.sensors)
