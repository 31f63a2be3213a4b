"""Physics every backend must show, written once and run on each simulator that is installed
(CI installs all three). Episodes go through the shared driver (`sims.episode.run_episode`),
so these also check what a dataset would record. Configs are tiny (see conftest.TINY).

Per-backend tolerances live in TOLERANCES, one named field each, with the reason for any
backend that differs from the defaults.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pytest

from sims.camera import Camera
from sims.config import SHAPES, GenerationConfig
from sims.episode import EpisodeResult, run_episode
from sims.policies import contact_face
from sims.press import (
    analytic_press_force,
    analytic_viscous_force,
    damping_time,
    measure_viscous_force,
    run_hanging,
    run_press,
)
from sims.scene import EpisodeSpec, sample_episode
from sims.schema import validate_steps
from tests.conftest import variant
from tracking.controller import face_below_top

SIMULATOR_MODULES = {"mujoco": ("mujoco",), "drake": ("pydrake",), "warp": ("warp", "newton")}
"""Python modules each backend needs; a backend whose simulator is missing is skipped."""

VERTICES_PER_SHAPE = {"rectangle": 4, "triangle": 3, "pentagon": 5}
PHYSICS_CELLS = 3
"""Tool cells for the physics tests: the default mesh (converged for the press, bench/press.py)."""
STATIC_PRESS_DEPTH = 0.003  # m past first touch in the press against the analytic cube
CONVERGENCE_DEPTH = 0.005  # m: the deepest press of bench/press.py
MESH_CONVERGENCE_REL = 0.03
"""Press force at the default mesh vs a 2× finer one (the tool issue's convergence rule)."""
PRESS_MU_GROUND = 1.0
"""Ground friction for the press test: high enough that a few-newton press cannot slide it."""
PRESS_DEPTH = 0.003  # m of indentation past first touch
PUSH_STEP = 0.0015  # m per control step
PUSH_STEPS = 16
PIVOT_STEPS = 20  # 4 press steps + 16 along the arc
PIVOT_TOP_MARGIN = 0.003  # m: the pivot test's tool face ends this far below the edge's top
PIVOT_FRICTION_MARGIN = 1.3  # the pivot test's μ exceeds the tipping threshold by 30 %
DYNAMIC_PRESS_SPEED = 0.02  # m/s; the pivots' press phase moves the tool 20–35 mm/s
REST_TILT_DEG = 36.0  # the tilted hanging test (a pentagon's sloped faces, pivot arcs)


@dataclass(frozen=True)
class Tolerances:
    """What each test accepts. Defaults hold for every backend unless TOLERANCES says why not."""

    press_force_residual: float = 2e-3  # N, |gravity + tool + ground| (x, z) on a block held
    press_moment_residual: float = 2e-4  # N·m, about the CoM
    press_min_force: float = 0.2  # N: the press must really load the block
    push_friction_rel: float = 0.15  # |mean tool fx − μ m g| / μ m g while sliding
    ground_friction_rel: float = 0.15  # |Σ env fx / Σ env fz| vs μ while sliding
    push_min_travel: float = 0.005  # m the block slides
    push_max_rotation_deg: float = 3.0  # the block slides, it does not tip
    pivot_min_rotation_deg: float = 5.0  # clockwise (θ decreases)
    pivot_vertex_drift: float = 0.003  # m the pivot vertex may move
    ee_pose_atol: float = 2e-4  # m, rad: reported vs commanded gripper pose (PD-tracked grips)
    rest_weight_rel: float = 0.02  # |Σ env fz − m g| / m g at rest after settling
    tool_volume_rel: float = 0.1  # enclosed volume of the handed-over surface vs edge³
    repeat_atol: float = 0.0  # same spec twice: 0 = bitwise identical arrays
    press_analytic_rel: float = 0.03  # |F − E·a·δ| / E·a·δ, face-clamped cube pressed δ
    hold_swing_rel: float = 0.01  # peak-to-peak tool force in a static hold / its mean
    hold_residual: float = 2e-3  # N, balance residual on the block in the press hold
    rest_offset: float = 1e-4  # m, hanging tool's free face vs nominal (sag ≈ 0.03 mm)
    rest_tilt_deg: float = 0.1
    convergence_cells: int | None = None
    """The coarse mesh of the convergence test (None: the default `tool.cells`)."""
    viscous_rel: float = 0.25
    """|F_viscous − β·E·a·v| / β·E·a·v in the dynamic press. A backend's time step adds to its
    apparent damping time: Drake, the reference, gives 1.17× at dt 2 ms (1.09× at 1 ms),
    MuJoCo's trilinear flex 1.08× at 1 ms (1.06× at 0.5 ms, 1.14× at 2 ms), its full flex
    0.91× (Saint Venant–Kirchhoff is softer), Warp 1.01× (bench/press.py). Warp's damping
    before it was matched gave 0.17×."""


TOLERANCES: dict[str, Tolerances] = {
    # MuJoCo's default, the trilinear flex, is stiffer than E·a·δ (+4 % at 3 mm: 8 control
    # nodes) and its soft contact swings up to 1.1 % in a hold (bench/press.py). Its 8 control
    # nodes, whatever tool.cells is, also let it sag twice Drake's (0.056 vs 0.028 mm) and,
    # tilted 36°, rest 0.148 mm / 0.168° off (Drake 0.079 mm / 0.068°): not refinable,
    # calibration is its remedy (docs/backends.md).
    "mujoco": Tolerances(
        press_analytic_rel=0.06, hold_swing_rel=0.015, rest_offset=1.6e-4, rest_tilt_deg=0.18
    ),
    # The full flex: Saint Venant–Kirchhoff softens in compression and the soft contact takes
    # ~0.1 mm of a 3 mm press: −10 % against E·a·δ (docs/backends.md).
    "mujoco:full": Tolerances(press_analytic_rel=0.15),
    # 27 control nodes: tilted 36° the hanging tool rests 0.105 mm / 0.098° off.
    "mujoco:quadratic": Tolerances(rest_offset=1.1e-4),
    "drake": Tolerances(),
    # Newton VBD's stable neo-Hookean material is stiffer than linear at 2–11 % strain: +2.5 %.
    # Its 6-cell mesh needs 360 iterations (~200 CPU-s for one press), so the suite checks
    # convergence from 2 to 4 cells (0.5 %); the default 3 → 6 is bench/press.py's (0.3 %).
    "warp": Tolerances(press_analytic_rel=0.05, convergence_cells=2),
}


VARIANTS = ("mujoco", "mujoco:full", "mujoco:quadratic", "drake", "warp")
"""Every backend, and MuJoCo with each of its tool models (`sim.mujoco.tool_dof`)."""


@pytest.fixture(params=VARIANTS)
def backend_name(request) -> str:
    name = request.param
    base = name.partition(":")[0]
    for module in SIMULATOR_MODULES[base]:
        pytest.importorskip(
            module, reason=f"backend {base!r} needs `{module}` (pip install 'drc[{base}]')"
        )
    return name


def _run(backend_for, cfg: GenerationConfig, spec: EpisodeSpec) -> EpisodeResult:
    return run_episode(backend_for(cfg), spec, Camera(cfg.camera), cfg)


def _ok(result: EpisodeResult) -> dict[str, np.ndarray]:
    assert result.status == "ok", result.reason
    return result.steps


def _quiet(cfg_factory, name: str, overrides: dict | None = None) -> GenerationConfig:
    """Tiny config without action noise and with a tool that bends: clean presses, pushes, arcs."""
    base = {
        "tool.cells": PHYSICS_CELLS,
        "policy.noise_translation": 0.0,
        "policy.noise_rotation": 0.0,
    }
    return cfg_factory(name, {**base, **(overrides or {})})


def test_settled_state_and_tool_surface(backend_name, tiny_config, backend_for):
    """After settling: time 0, the gripper where commanded, the block resting on its weight,
    and a closed outward tool surface in world coordinates around the commanded pose."""
    cfg = tiny_config(backend_name)
    spec = sample_episode(cfg, 0)
    tol = TOLERANCES[backend_name]
    r = backend_for(cfg).reset([spec]).world(0)
    assert r.failure is None, r.failure
    assert r.time == 0.0
    np.testing.assert_allclose(r.ee_pose, spec.ee_pose0, rtol=0, atol=tol.ee_pose_atol)
    np.testing.assert_allclose(r.block_pose, spec.block_pose0, atol=1e-3)
    weight = spec.mass * spec.gravity
    assert abs(r.env_force[:, 1].sum() - weight) <= tol.rest_weight_rel * weight
    assert not r.tool_in_contact

    verts, tris = np.asarray(r.tool_surface_vertices), np.asarray(r.tool_surface_triangles)
    assert verts.ndim == 2 and verts.shape[1] == 3 and np.all(np.isfinite(verts))
    assert tris.ndim == 2 and tris.shape[1] == 3 and tris.min() >= 0 and tris.max() < len(verts)
    edges = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2), "tool surface is not closed"
    a, b, c = (verts[tris[:, i]] for i in range(3))
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6  # > 0 only if outward
    assert volume == pytest.approx(spec.tool.size**3, rel=tol.tool_volume_rel)
    x, z, th = spec.ee_pose0
    centre = np.array(
        [x + np.sin(th) * spec.tool.size / 2, 0.0, z - np.cos(th) * spec.tool.size / 2]
    )
    np.testing.assert_allclose(verts.mean(0), centre, atol=2e-3)
    assert verts[:, 1].min() == pytest.approx(-spec.tool.size / 2, abs=1e-3)
    assert verts[:, 1].max() == pytest.approx(spec.tool.size / 2, abs=1e-3)


def test_quasi_static_press_balances(backend_name, tiny_config, backend_for):
    """Pressing into a block that cannot slide, then holding: the labels close the planar
    balance of the block to the converged defaults' 2e-3 N."""
    cfg = _quiet(tiny_config, backend_name, {"policy.max_steps": 6})
    base = sample_episode(cfg, 0)  # push, rectangle: tool flush with its −x face
    into = contact_face(base.ee_pose0, base.tool.size).normal
    actions = np.zeros((6, 3))
    actions[:4, :2] = into * (cfg.policy.start_gap + PRESS_DEPTH) / 4  # press, then hold 2
    spec = dataclasses.replace(base, actions=actions, mu_ground=PRESS_MU_GROUND)
    steps = _ok(_run(backend_for, cfg, spec))
    tol = TOLERANCES[backend_name]
    loaded = steps["tool_in_contact"] & (np.linalg.norm(steps["tool_force"], axis=1) > 0.05)
    assert loaded[-2:].all(), "the press never loaded the block"
    assert np.linalg.norm(steps["tool_force"][-1]) >= tol.press_min_force
    res = steps["balance_residual"][-2:]  # the hold: quasi-static (first touch is an impact)
    assert np.abs(res[:, :2]).max() <= tol.press_force_residual, res
    assert np.abs(res[:, 2]).max() <= tol.press_moment_residual, res
    moved = np.abs(steps["block_pose"][-1] - steps["block_pose"][0])
    assert moved[0] < 1e-3 and moved[2] < np.deg2rad(1.0), "the block should stay put"


def test_push_slides_block_with_coulomb_friction(backend_name, tiny_config, backend_for):
    """A push along +x slides the block along +x; while it slides the tool's force is μ·m·g
    and the ground's forces lie on the friction cone's edge."""
    cfg = _quiet(tiny_config, backend_name, {"policy.max_steps": PUSH_STEPS})
    base = sample_episode(cfg, 0)  # push, rectangle
    actions = np.zeros((PUSH_STEPS, 3))
    actions[:, 0] = PUSH_STEP
    spec = dataclasses.replace(base, actions=actions)
    steps = _ok(_run(backend_for, cfg, spec))
    tol = TOLERANCES[backend_name]
    pose = steps["block_pose"]
    assert pose[-1, 0] - pose[0, 0] >= tol.push_min_travel
    assert abs(pose[-1, 1] - pose[0, 1]) < 1e-3
    assert np.abs(np.rad2deg(pose[:, 2] - pose[0, 2])).max() <= tol.push_max_rotation_deg
    speed = np.diff(pose[:, 0]) / cfg.policy.control_period
    sliding = np.flatnonzero(speed > 0.5 * PUSH_STEP / cfg.policy.control_period) + 1
    assert len(sliding) >= 4, f"block slid in only {len(sliding)} steps"
    mu_mg = spec.mu_ground * spec.mass * spec.gravity
    fx = steps["tool_force"][sliding, 0].mean()
    assert abs(fx - mu_mg) <= tol.push_friction_rel * mu_mg, (fx, mu_mg)
    env = steps["env_force"][sliding].sum(axis=(0, 1))
    assert env[0] < 0 < env[1]
    assert abs(-env[0] / env[1] - spec.mu_ground) <= tol.ground_friction_rel * spec.mu_ground


def _tips_before_sliding(spec: EpisodeSpec) -> bool:
    """A horizontal push at the tool's height h tips the block about its far bottom vertex
    before it slides when F·h > m·g·lever, i.e. while F = μ·m·g: μ > lever / h (with margin:
    at lower friction a pivot attempt slides the block, which is physics, not a failure)."""
    v = spec.vertices_world(spec.block_pose0)
    lever = v[spec.pivot_vertex, 0] - spec.block_pose0[0]
    height = contact_face(spec.ee_pose0, spec.tool.size).centre[1]
    return spec.mu_ground > PIVOT_FRICTION_MARGIN * lever / height


def _pivot_spec(cfg: GenerationConfig) -> EpisodeSpec:
    """The first rectangle pivot whose tool face lies wholly on the contacted edge (a tool
    overhanging the block's top wraps its corner and presses it down instead) and whose
    friction lets it tip rather than slide."""
    for index in range(1, 400, 2):  # odd episodes are pivots (rectangles only in this config)
        spec = sample_episode(cfg, index)
        if face_below_top(spec) >= PIVOT_TOP_MARGIN and _tips_before_sliding(spec):
            return spec
    raise AssertionError("no pivot episode with the tool below the block's top")


def test_pivot_rotates_block_about_its_vertex(backend_name, tiny_config, backend_for):
    """Press, then follow a clockwise arc about the far bottom vertex: the block tips
    clockwise (θ decreases) about that vertex, which stays put on the ground."""
    cfg = _quiet(
        tiny_config, backend_name, {"policy.max_steps": PIVOT_STEPS, "scene.shapes": ["rectangle"]}
    )
    spec = _pivot_spec(cfg)
    assert spec.primitive == "pivot" and spec.pivot_vertex >= 0
    steps = _ok(_run(backend_for, cfg, spec))
    tol = TOLERANCES[backend_name]
    theta = np.rad2deg(steps["block_pose"][:, 2])
    assert theta[-1] <= -tol.pivot_min_rotation_deg, theta
    assert theta.max() < 1.0
    pivot = np.array([spec.vertices_world(p)[spec.pivot_vertex] for p in steps["block_pose"]])
    assert np.linalg.norm(pivot - pivot[0], axis=1).max() <= tol.pivot_vertex_drift
    assert steps["vertex_contact"][:, spec.pivot_vertex].mean() >= 0.8


@pytest.mark.parametrize("shape", SHAPES)
def test_every_shape_generates_valid_episodes(backend_name, tiny_config, backend_for, shape):
    cfg = tiny_config(backend_name, {"scene.shapes": [shape]})
    for index, primitive in ((0, "push"), (1, "pivot")):
        spec = sample_episode(cfg, index)
        assert (spec.shape, spec.primitive) == (shape, primitive)
        result = _run(backend_for, cfg, spec)
        steps = _ok(result)
        n = validate_steps(steps, spec.num_vertices, cfg.camera.points)
        assert n >= 2 and steps["tool_in_contact"].any()
        assert result.metadata["backend"] == backend_name.partition(":")[0]
        assert result.metadata["num_vertices"] == VERTICES_PER_SHAPE[shape]


def test_same_spec_gives_identical_arrays(backend_name, tiny_config, backend_for):
    from sims.backends.base import make_backend

    cfg = tiny_config(backend_name)
    spec = sample_episode(cfg, 1)
    first = _ok(_run(backend_for, cfg, spec))
    again = _ok(_run(backend_for, cfg, spec))  # same backend object, reused
    fresh_backend = make_backend(cfg)
    try:
        fresh = _ok(run_episode(fresh_backend, spec, Camera(cfg.camera), cfg))
    finally:
        fresh_backend.close()
    atol = TOLERANCES[backend_name].repeat_atol
    for other in (again, fresh):
        assert other.keys() == first.keys()
        for key in first:
            if atol == 0.0:
                np.testing.assert_array_equal(other[key], first[key], err_msg=key)
            else:
                np.testing.assert_allclose(other[key], first[key], rtol=0, atol=atol, err_msg=key)


@pytest.mark.parametrize(
    "blowup",
    [
        pytest.param((0.3, 0.0, 0.0), id="tool-thrown-through-block"),
        pytest.param((float("nan"), 0.0, 0.0), id="nan-action"),
    ],
)
def test_exploding_episode_is_rejected(backend_name, tiny_config, backend_for, blowup):
    """A wild command makes the world explode (runaway block, deep penetration or NaN): the
    episode is rejected with its reason and no step arrays are returned."""
    cfg = tiny_config(backend_name)
    base = sample_episode(cfg, 0)
    actions = base.actions.copy()
    actions[1] = blowup
    spec = dataclasses.replace(base, actions=actions)
    result = _run(backend_for, cfg, spec)
    assert result.status == "rejected"
    assert result.steps is None
    assert result.reason and "never touched" not in result.reason
    assert result.metadata["status"] == "rejected"
    assert result.metadata["reason"] == result.reason
    # the backend must still run a normal episode afterwards
    _ok(_run(backend_for, cfg, base))


def _default_config(cfg_factory, name: str, overrides: dict | None = None) -> GenerationConfig:
    """The backend's defaults (no tiny overrides): what the convergence claims are about."""
    from sims.config import load_generation_config

    return load_generation_config(None, {**variant(name), **(overrides or {})})


@pytest.mark.parametrize("tilt_deg", [0.0, REST_TILT_DEG])
def test_press_matches_a_face_clamped_cube(backend_name, backend_for, tilt_deg):
    """The tool pressed onto a block's top face (level, or sloped with the tool tilted along
    its normal) and held: force E·a·δ (whole top face clamped, free face on the block), a
    static hold, and the block's balance closed by the labels."""
    cfg = _default_config(None, backend_name)
    tol = TOLERANCES[backend_name]
    r = run_press(backend_for(cfg), cfg, STATIC_PRESS_DEPTH, np.radians(tilt_deg))
    assert not r.failure, r.failure
    expected = analytic_press_force(sample_episode(cfg, 0).tool, STATIC_PRESS_DEPTH)
    assert r.force == pytest.approx(expected, rel=tol.press_analytic_rel)
    assert r.swing_rel <= tol.hold_swing_rel, r.hold_forces
    assert r.residual <= tol.hold_residual
    assert r.penetration <= cfg.sim.max_penetration


@pytest.mark.parametrize("tilt_deg", [0.0, REST_TILT_DEG])
def test_hanging_tool_rests_at_its_nominal_pose(backend_name, backend_for, tilt_deg):
    """Upright and tilted: the free face rests within the rule of its undeformed pose."""
    cfg = _default_config(None, backend_name)
    tol = TOLERANCES[backend_name]
    h = run_hanging(backend_for(cfg), cfg, np.radians(tilt_deg))
    assert not h.failure, h.failure
    assert h.offset <= tol.rest_offset and abs(h.tilt_deg) <= tol.rest_tilt_deg, h
    assert h.sag > 0  # it hangs under its own weight


@pytest.mark.slow
def test_dynamic_press_viscous_force_is_kelvin_voigt(backend_name, backend_for):
    """The tool pressed at a constant speed: the rate-dependent part of its force is the
    Kelvin–Voigt viscous force β·E·a·v of its material damping time β."""
    cfg = _default_config(None, backend_name)
    tool = sample_episode(cfg, 0).tool
    force = measure_viscous_force(backend_for(cfg), cfg, DYNAMIC_PRESS_SPEED)
    expected = analytic_viscous_force(tool, DYNAMIC_PRESS_SPEED, damping_time(cfg))
    assert force == pytest.approx(expected, rel=TOLERANCES[backend_name].viscous_rel)


@pytest.mark.slow
def test_press_force_is_converged_in_the_mesh(backend_name, backend_for):
    """The default mesh (Warp: `convergence_cells`) vs a 2× finer one: the press force moves
    < 3 %."""
    cells = TOLERANCES[backend_name].convergence_cells
    cfg = _default_config(None, backend_name, {"tool.cells": cells} if cells else None)
    fine = _default_config(None, backend_name, {"tool.cells": 2 * cfg.tool.cells})
    coarse = run_press(backend_for(cfg), cfg, CONVERGENCE_DEPTH)
    refined = run_press(backend_for(fine), fine, CONVERGENCE_DEPTH)
    assert not coarse.failure and not refined.failure
    assert coarse.force == pytest.approx(refined.force, rel=MESH_CONVERGENCE_REL)


def test_every_registered_backend_has_its_options_section():
    """One registry (`sims.config.BACKENDS`): each name has its `[sim.<name>]` options and an
    importable target, and an unknown name is refused naming the field."""
    from sims.backends.base import UnknownBackendError, backend_class
    from sims.config import BACKENDS, ConfigError, SimConfig, load_generation_config

    for name, entry in BACKENDS.items():
        assert SimConfig.model_fields[name].annotation is entry.options
        assert ":" in entry.target and entry.target.startswith("sims.backends.")
    with pytest.raises(ConfigError, match=r"sim\.backend.*known: mujoco, drake, warp"):
        load_generation_config(None, {"sim.backend": "bullet"})
    with pytest.raises(UnknownBackendError, match=r"sim\.backend"):
        backend_class("bullet")
