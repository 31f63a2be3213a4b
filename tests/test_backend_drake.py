"""Drake-specific checks: the tool's tetrahedral mesh, the block's corner spheres, the grip, and
that a bad mesh or a diverging command rejects the episode with its reason. The physics shared
with every backend is in tests/test_backends.py."""

import dataclasses

import numpy as np
import pytest

from sims.config import load_generation_config
from sims.scene import sample_episode, shape_polygon
from sims.tetmesh import MeshError, cube_tet_mesh, tet_volumes, write_vtk
from sims.tool import gripper_to_world

SIZE = 0.046


@pytest.mark.parametrize("cells", [1, 2, 3])
def test_cube_mesh_is_conforming_and_outward(cells):
    m = cube_tet_mesh(SIZE, cells)
    assert len(m.tets) == 6 * cells**3
    assert len(m.vertices) == (cells + 1) ** 3
    assert np.all(tet_volumes(m.vertices, m.tets) > 0)
    assert m.volume == pytest.approx(SIZE**3, rel=1e-12)
    # 2 boundary triangles per boundary quad; the surface is closed (each edge in 2 faces).
    assert len(m.surface) == 12 * cells**2
    edges = np.sort(
        np.concatenate([m.surface[:, [0, 1]], m.surface[:, [1, 2]], m.surface[:, [2, 0]]]), axis=1
    )
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)
    # Divergence theorem: Σ (centroid · n) area / 3 = volume only for outward normals.
    a, b, c = (m.vertices[m.surface[:, i]] for i in range(3))
    flux = np.einsum("ij,ij->i", (a + b + c) / 3, np.cross(b - a, c - a) / 2).sum() / 3
    assert flux == pytest.approx(SIZE**3, rel=1e-9)
    # Gripper frame: top face at z = 0, +x face at a/2, hanging along −z.
    np.testing.assert_allclose(m.vertices.min(0), [-SIZE / 2, -SIZE / 2, -SIZE])
    np.testing.assert_allclose(m.vertices.max(0), [SIZE / 2, SIZE / 2, 0.0], atol=1e-15)


def test_bad_mesh_is_refused():
    with pytest.raises(MeshError):
        cube_tet_mesh(SIZE, 0)
    with pytest.raises(MeshError):
        cube_tet_mesh(-1.0, 2)


def test_vtk_loads_in_drake(tmp_path):
    pytest.importorskip("pydrake")
    from pydrake.geometry import Convex

    m = cube_tet_mesh(SIZE, 2)
    path = write_vtk(m, tmp_path / "tool.vtk")

    # Drake reads the tetrahedral .vtk (its convex hull is the cube).
    hull = Convex(str(path)).GetConvexHull()
    assert hull.num_vertices() == 8
    corners = np.array([hull.vertex(i) for i in range(8)])
    np.testing.assert_allclose(corners.min(0), [-SIZE / 2, -SIZE / 2, -SIZE], atol=1e-12)
    np.testing.assert_allclose(corners.max(0), [SIZE / 2, SIZE / 2, 0.0], atol=1e-12)


def test_corner_spheres_rest_on_the_vertices():
    pytest.importorskip("pydrake")
    from sims.backends.drake_fem import _corner_centres

    r = 2e-4
    for shape, params in [
        ("rectangle", {"width": 0.06, "height": 0.1}),
        ("triangle", {"width": 0.06, "height": 0.1}),
        ("pentagon", {"side": 0.06}),
    ]:
        v = shape_polygon(shape, params)
        c = _corner_centres(v, r)
        np.testing.assert_allclose(np.linalg.norm(c - v, axis=1), r)
        # Bottom vertices whose corner contains "up": straight above, so the resting ground
        # contact point is the vertex itself (the triangle's acute corner: on its bisector).
        above = np.isclose(v[:, 1], 0.0)
        if shape == "triangle":
            above[1] = False
        np.testing.assert_allclose(c[above] - v[above], [[0.0, r]] * above.sum(), atol=1e-15)


def _tiny_cfg(**kw):
    over = {"policy.max_steps": 3, "policy.settle_time": 0.02, "tool.cells": 2}
    over.update(kw)
    return load_generation_config(None, over)


def test_bad_episode_rejected_with_reason():
    pytest.importorskip("pydrake")
    from sims.backends.drake_fem import DrakeFemBackend

    cfg = _tiny_cfg()
    spec = sample_episode(cfg, 0)
    b = DrakeFemBackend(cfg)
    bad = b.reset([dataclasses.replace(spec, mu_tool=-1.0)]).world(0)
    assert bad.failure and "friction is negative" in bad.failure
    ok = b.reset([spec]).world(0)
    assert ok.failure is None
    nan = b.step(np.array([[np.nan, 0.0, 0.0]]), np.array([True])).world(0)
    assert nan.failure and "NaN" in nan.failure
    b.close()


def test_settled_block_and_tool_surface():
    pytest.importorskip("pydrake")
    from sims.backends.drake_fem import DrakeFemBackend

    cfg = _tiny_cfg(**{"policy.settle_time": 0.1})
    spec = sample_episode(cfg, 0)
    b = DrakeFemBackend(cfg)
    r = b.reset([spec]).world(0)
    assert r.failure is None
    # Resting: the ground carries the weight; nothing touches the tool yet.
    np.testing.assert_allclose(r.env_force.sum(0), [0.0, spec.mass * spec.gravity], atol=5e-3)
    assert not r.tool_in_contact
    np.testing.assert_allclose(r.block_pose, spec.block_pose0, atol=1e-4)
    # The handed-over surface is the cube held by the gripper; held sideways (θ = π/2) its
    # free end sags ≈ 0.1 mm under its own weight.
    v = r.tool_surface_vertices
    assert v.shape == (26, 3) and r.tool_surface_triangles.shape == (48, 3)
    tool = spec.tool
    rest = gripper_to_world(spec.ee_pose0, tool.nodes[tool.surface_nodes])
    np.testing.assert_allclose(v, rest, atol=2e-4)
    assert v[:, 1].min() == pytest.approx(-SIZE / 2, abs=1e-6)
    assert b.settings()["tets"] == 48
    b.close()
