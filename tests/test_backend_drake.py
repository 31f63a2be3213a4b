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
SAME_HANG_ATOL = 0.0
"""m, deg: two configs that simulate the same tool mesh hang it identically (one simulator,
one process, the same episode: bitwise)."""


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


APEX_EPISODE = 15
"""A triangle pivot of the default config that slides (μ_ground 0.28 is below the tipping
threshold): the arc carries the tool up the vertical edge until the block's apex presses
into the tool's face (from step ≈ 10)."""
APEX_STEPS = 30  # control steps run (the ratio exceeds 1.3 μ_tool from step 24)
APEX_ZONE = 0.006  # m: "at the apex" = the tool point within this far below it
APEX_RATIO_MIN = 1.3
"""Drake's |tangential| / normal tool force along the contacted edge reaches this multiple of
μ_tool at the apex (1.9 in this episode); a Coulomb contact on the edge stays ≤ 1."""
APEX_FACET_TILT_MIN_DEG = 10.0
"""Drake's contact polygons there lie on the tool's folded surface: their normals are at
least this far (area-weighted mean; 17–45° in this episode) from both block faces that meet
at the apex."""
APEX_MUJOCO_RATIO_MAX = 1.05  # MuJoCo's contacts take the block's geometry: ≤ 1.0 μ_tool


def _edge_frame(spec, pose):
    """The contacted edge's apex (its upper end, world), downward unit tangent and inward
    unit normal (world) at block pose `pose`."""
    from sims.frames import transform_points

    v = transform_points(pose, spec.vertices)
    p0, p1 = v[spec.contact_edge], v[(spec.contact_edge + 1) % spec.num_vertices]
    apex, low = (p0, p1) if p0[1] > p1[1] else (p1, p0)
    down = (low - apex) / np.linalg.norm(low - apex)
    inward = np.array([-down[1], down[0]]) if p0[1] > p1[1] else np.array([down[1], -down[0]])
    return apex, down, inward


def _apex_ratios(spec, steps):
    """Per in-contact step: (|f_t| / f_n / μ_tool along the contacted edge, m below the apex
    of the tool point)."""
    out = []
    for t in np.flatnonzero(steps["tool_in_contact"]):
        apex, down, inward = _edge_frame(spec, steps["block_pose"][t])
        f = steps["tool_force"][t]
        fn = max(float(f @ inward), 1e-9)
        below = float((steps["tool_point"][t] - apex) @ down)
        out.append((abs(float(f @ down)) / fn / spec.mu_tool, below))
    return np.array(out)


@pytest.mark.slow
def test_triangle_apex_contact_normals_follow_the_tool_surface():
    """Sliding triangle pivot: where the block's apex presses into the tool, Drake puts its
    contact polygons on the tool's surface triangles (folded around the apex) and pushes along
    their normals, so the force along the edge exceeds μ_tool × the force into it; MuJoCo,
    whose contacts take the block's geometry, stays within the Coulomb cone."""
    pytest.importorskip("pydrake")
    pytest.importorskip("mujoco")
    from sims.backends.drake_fem import DrakeFemBackend
    from sims.backends.mujoco_flex import MujocoFlexBackend
    from sims.episode import run_episode
    from sims.frames import rot

    facets: list[tuple[float, float]] = []  # per step: (area-weighted tilt deg, area m²)

    class Probe(DrakeFemBackend):
        def _state(self, t):
            r = super()._state(t)
            res = self._contact_port.Eval(self._plant_context)
            _, _, n_edge = _edge_frame(self._spec, np.zeros(3))
            v = self._spec.vertices
            apex_i = int(np.argmax(v[:, 1]))
            side = v[apex_i] - v[apex_i - 1]  # the other face at the apex (block frame)
            n_side = np.array([side[1], -side[0]]) / np.linalg.norm(side)
            tilt, area = [], []
            for i in range(res.num_deformable_contacts()):
                mesh = res.deformable_contact_info(i).contact_mesh()
                for j in range(mesh.num_faces()):
                    n3 = np.asarray(mesh.face_normal(j))
                    if abs(n3[1]) > 0.5:  # the tool's end faces (±y), bulging into the block
                        continue
                    n = rot(r.block_pose[2]).T @ n3[[0, 2]]
                    n /= np.linalg.norm(n)
                    off = [np.degrees(np.arccos(min(1.0, abs(n @ m)))) for m in (n_edge, n_side)]
                    tilt.append(min(off))
                    area.append(mesh.area(j))
            a = float(np.sum(area))
            facets.append((float(np.dot(tilt, area) / a) if a > 0 else 0.0, a))
            return r

    cfg = load_generation_config(None, {"sim.backend": "drake"})
    spec = sample_episode(cfg, APEX_EPISODE)
    assert spec.shape == "triangle" and spec.primitive == "pivot"
    spec = dataclasses.replace(spec, actions=spec.actions[:APEX_STEPS])
    drake = Probe(cfg)
    steps = run_episode(drake, spec, None, cfg).steps
    drake.close()
    ratios = _apex_ratios(spec, steps)
    at_apex = (ratios[:, 1] >= 0) & (ratios[:, 1] <= APEX_ZONE)
    over = at_apex & (ratios[:, 0] > APEX_RATIO_MIN)
    assert over.any(), ratios
    contact = np.flatnonzero(steps["tool_in_contact"])
    tilts = np.array([facets[t][0] for t in contact[over]])
    assert tilts.min() >= APEX_FACET_TILT_MIN_DEG, tilts
    # Earlier, with the face flat on the edge, the polygons lie on the block's face.
    assert facets[contact[0] + 2][0] < 1.0

    mj_cfg = load_generation_config(None, {"sim.backend": "mujoco"})
    mj = run_episode(MujocoFlexBackend(mj_cfg), spec, None, mj_cfg).steps
    mj_ratios = _apex_ratios(spec, mj)
    assert ((mj_ratios[:, 1] >= 0) & (mj_ratios[:, 1] <= APEX_ZONE)).any()  # it is there too
    assert mj_ratios[:, 0].max() <= APEX_MUJOCO_RATIO_MAX, mj_ratios


def test_hanging_test_measures_the_mesh_drake_simulates():
    """With `sim.drake.tool_cells` the tool Drake simulates has another mesh than the one
    described: the hanging test measures the simulated tool's free face, the same as a config
    that describes that mesh."""
    pytest.importorskip("pydrake")
    from sims.backends.base import make_backend
    from sims.press import run_hanging

    hangs = []
    for cells in ({"tool.cells": 2, "sim.drake.tool_cells": 1}, {"tool.cells": 1}):
        cfg = load_generation_config(
            None, {"sim.backend": "drake", "policy.settle_time": 0.1, **cells}
        )
        backend = make_backend(cfg)
        try:
            hangs.append(run_hanging(backend, cfg))
        finally:
            backend.close()
    remeshed, described = hangs
    assert not remeshed.failure and remeshed.sag > 0
    for field in ("offset", "sag", "tilt_deg"):
        got, want = getattr(remeshed, field), getattr(described, field)
        assert got == pytest.approx(want, abs=SAME_HANG_ATOL), field
