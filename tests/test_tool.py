"""The one tool description (`sims.tool`): mesh, masses, the grip in metres, the gripper map,
the material a backend's options make, the substep rule (`sims.timing`) and the penetration
measure. Pure numpy: no simulator needed."""

import json

import numpy as np
import pytest

from sims.config import ConfigError, load_generation_config
from sims.policies import contact_face
from sims.scene import EpisodeSpec, sample_episode
from sims.timing import Timing
from sims.tool import (
    Tool,
    ToolError,
    gripper_point_velocity,
    gripper_to_world,
    penetration_depth,
)

SIZE, DENSITY = 0.046, 30.0
GEOMETRY_ATOL = 1e-12  # m: exact geometry, float rounding only


def _tool(cells: int, grip: float = SIZE) -> Tool:
    return Tool(SIZE, cells, 1.1e4, 0.1, DENSITY, grip)


@pytest.mark.parametrize("cells", [1, 2, 3, 6])
def test_mass_is_lumped_symmetrically_and_sums_to_the_cube(cells):
    t = _tool(cells)
    assert t.node_mass.sum() == pytest.approx(DENSITY * SIZE**3, rel=1e-12)  # 2.92 g
    n = cells + 1
    m = t.node_mass.reshape(n, n, n)
    # mirror-symmetric in x and y: the tool hangs straight whatever the tetrahedral split
    np.testing.assert_allclose(m, m[::-1], rtol=1e-12)
    np.testing.assert_allclose(m, m[:, ::-1], rtol=1e-12)


@pytest.mark.parametrize("cells", [1, 2, 3, 6])
def test_default_grip_holds_the_whole_top_face(cells):
    t = Tool.from_config(load_generation_config(None, {"tool.cells": cells}).tool)
    assert t.grip_width == pytest.approx(SIZE)
    top = np.abs(t.nodes[:, 2]) < GEOMETRY_ATOL
    np.testing.assert_array_equal(t.held, top)
    assert t.held.sum() == (cells + 1) ** 2


def test_grip_is_defined_in_metres_not_by_the_mesh():
    """A 16 mm grip holds the nodes within ±8 mm of the face centre at any resolution: the
    held nodes span the same 15.3 mm at 3, 6 and 12 cells."""
    for cells in (3, 6, 12):
        t = _tool(cells, 0.016)
        held = t.nodes[t.held]
        assert np.all(np.abs(held[:, :2]) <= 0.008 + GEOMETRY_ATOL)
        assert held[:, 0].max() - held[:, 0].min() == pytest.approx(SIZE / 3)


def test_a_grip_that_holds_too_few_nodes_is_refused_naming_the_field():
    with pytest.raises(ToolError, match=r"tool\.grip_width"):
        _tool(4, 0.005)  # only the face-centre node
    with pytest.raises(ToolError, match=r"tool\.grip_width"):
        _tool(3, 0.05)  # wider than the tool
    with pytest.raises(ConfigError, match=r"tool\.grip_width"):
        load_generation_config(None, {"tool.grip_width": -0.01})


def test_surface_is_closed_and_outward():
    t = _tool(3)
    v, tri = t.nodes[t.surface_nodes], t.surface_triangles
    a, b, c = (v[tri[:, i]] for i in range(3))
    assert np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6 == pytest.approx(SIZE**3)


def test_gripper_map_turns_the_tool_counter_clockwise():
    """θ = π/2 points the tool along +x: its free-face centre (0, 0, −a) lands a to the right."""
    p = gripper_to_world(np.array([0.1, 0.2, np.pi / 2]), np.array([0.0, 0.0, -SIZE]))
    np.testing.assert_allclose(p, [0.1 + SIZE, 0.0, 0.2], atol=GEOMETRY_ATOL)
    p = gripper_to_world(np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.0, -SIZE]))
    np.testing.assert_allclose(p, [0.1 + SIZE * np.sin(0.3), 0.0, 0.2 - SIZE * np.cos(0.3)])
    # a point at r from the origin of a gripper turning at ω moves at ω × r
    v = gripper_point_velocity(np.zeros(3), np.array([0.0, 0.0, 2.0]), np.array([[0.0, 0, -1]]))
    np.testing.assert_allclose(v, [[2.0, 0.0, 0.0]])


def test_scripted_start_puts_the_free_face_flush_with_the_contacted_edge():
    cfg = load_generation_config(None, {"policy.noise_translation": 0.0})
    for index in range(6):
        spec = sample_episode(cfg, index)
        face = contact_face(spec.ee_pose0, spec.tool.size)
        v = spec.vertices_world(spec.block_pose0)
        p0, p1 = v[spec.contact_edge], v[(spec.contact_edge + 1) % len(v)]
        edge = (p1 - p0) / np.linalg.norm(p1 - p0)
        inward = np.array([edge[1], -edge[0]]) * -1  # the edge's inward normal (CCW polygon)
        np.testing.assert_allclose(face.normal, inward, atol=1e-9)
        gap = (p0 - face.corners) @ inward
        np.testing.assert_allclose(gap, cfg.policy.start_gap, atol=1e-9)


def test_substeps_never_exceed_the_configured_step():
    st = Timing(0.05, 0.2).stepping(0.002)
    assert (st.substeps, st.dt, st.settle_substeps) == (25, pytest.approx(0.002), 100)
    for dt in (0.003, 0.0021, 0.0049, 0.05, 0.07):
        st = Timing(0.05, 0.1).stepping(dt)
        assert st.dt <= dt + 1e-15 and st.substeps * st.dt == pytest.approx(0.05)
        assert st.settle_substeps == round(0.1 / st.dt)


def test_penetration_measure_against_hand_computed_cases():
    block = np.array([[-0.04, 0.0], [0.04, 0.0], [0.04, 0.04], [-0.04, 0.04]])  # resting
    outside = np.array([[0.0, 0.0, 0.05]])
    inside = np.array([[0.0, 0.0, 0.039], [0.039, 0.01, 0.02]])  # 1 mm below the top, 1 mm in
    beyond_depth = np.array([[0.0, 0.06, 0.03]])  # |y| past the block's depth
    assert penetration_depth(outside, block, 0.045) == 0.0
    assert penetration_depth(inside, block, 0.045) == pytest.approx(0.001)
    assert penetration_depth(beyond_depth, block, 0.045) == 0.0
    sunk = block - [0.0, 0.0015]  # the block 1.5 mm into the ground
    assert penetration_depth(outside, sunk, 0.045) == pytest.approx(0.0015)


def test_spec_carries_the_grip():
    cfg = load_generation_config(None, {"tool.grip_width": 0.03})
    spec = sample_episode(cfg, 0)
    assert spec.tool.grip_width == 0.03
    assert spec.timing == Timing(cfg.policy.control_period, cfg.policy.settle_time)
    # One Tool per description: every episode shares its mesh.
    assert sample_episode(cfg, 1).tool is spec.tool


def test_backend_options_make_the_simulated_material():
    """`Tool.simulated` is the one place a backend's options change the tool: defaults keep
    the described tool itself; youngs_scale, poissons_ratio and tool_cells where set."""
    cfg = load_generation_config(None, {})
    tool = Tool.from_config(cfg.tool)
    for options in (cfg.sim.mujoco, cfg.sim.warp, cfg.sim.drake):
        assert tool.simulated(options) is tool
    scaled = load_generation_config(
        None, {"sim.warp.youngs_scale": 2.0, "sim.warp.poissons_ratio": 0.3}
    ).sim.warp
    got = tool.simulated(scaled)
    assert got.youngs_modulus == 2.0 * tool.youngs_modulus and got.poissons_ratio == 0.3
    assert (got.size, got.cells, got.density) == (tool.size, tool.cells, tool.density)
    remeshed = load_generation_config(None, {"sim.drake.tool_cells": 3}).sim.drake
    assert tool.simulated(remeshed).cells == 3


def test_spec_reads_back_from_its_stored_metadata():
    """The stored spec (flat `tool_*`, control_period and settle_time keys: the dataset
    schema) reads back into the same spec."""
    spec = sample_episode(load_generation_config(None, {}), 1)
    meta = spec.to_metadata()
    assert {"tool_size", "tool_cells", "control_period", "settle_time"} <= set(meta)
    assert "tool" not in meta and "timing" not in meta
    back = EpisodeSpec.from_metadata(json.loads(json.dumps(meta)))
    assert back.tool == spec.tool and back.timing == spec.timing
    assert back.to_metadata() == meta
    with pytest.raises(ValueError, match="tool_cells"):
        EpisodeSpec.from_metadata({k: v for k, v in meta.items() if k != "tool_cells"})
