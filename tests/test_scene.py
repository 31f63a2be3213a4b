"""Scene sampling (paper Table I), scripted policies and configuration errors."""

import numpy as np
import pytest

from sims.config import ConfigError, GenerationConfig, load_generation_config, parse_config
from sims.policies import tool_corners
from sims.scene import polygon_moments, sample_episode, shape_polygon

GEOMETRY_TOL = 1e-12  # exact polygon formulas: only round-off


def test_polygon_moments_match_closed_forms():
    w, h = 0.08, 0.12
    area, c, (sxx, szz, sxz) = polygon_moments(
        shape_polygon("rectangle", {"width": w, "height": h})
    )
    assert area == pytest.approx(w * h, abs=GEOMETRY_TOL)
    np.testing.assert_allclose(c, [w / 2, h / 2], atol=GEOMETRY_TOL)
    np.testing.assert_allclose([sxx, szz, sxz], [w**2 / 12, h**2 / 12, 0.0], atol=GEOMETRY_TOL)
    area, c, (_, _, sxz) = polygon_moments(shape_polygon("triangle", {"width": w, "height": h}))
    assert area == pytest.approx(w * h / 2)
    np.testing.assert_allclose(c, [w / 3, h / 3], atol=GEOMETRY_TOL)
    assert sxz == pytest.approx(-(w * h) / 36, rel=1e-9)  # -b²h²/72 per area b·h/2
    pent = shape_polygon("pentagon", {"side": 0.07})
    sides = np.linalg.norm(np.roll(pent, -1, 0) - pent, axis=1)
    np.testing.assert_allclose(sides, 0.07, atol=GEOMETRY_TOL)


def test_samples_stay_in_table_one_ranges():
    cfg = GenerationConfig()
    kinds = set()
    for i in range(60):
        e = sample_episode(cfg, i)
        kinds.add((e.primitive, e.shape))
        assert 0.3 <= e.mass <= 0.43
        assert 0.2 <= e.mu_ground <= 0.8
        if e.shape == "pentagon":
            assert 0.05 <= e.shape_params["side"] <= 0.1
        else:
            assert 0.05 <= e.shape_params["width"] <= 0.1
            assert 0.08 <= e.shape_params["height"] <= 0.15
        verts = e.vertices_world(e.block_pose0)
        assert verts[:, 1].min() == pytest.approx(0.0, abs=GEOMETRY_TOL)  # resting on the table
        # The tool starts clear of the table and outside the block, `start_gap` away.
        assert tool_corners(e.ee_pose0, e.tool.size)[:, 1].min() >= cfg.policy.clearance - 1e-12
        assert e.actions.shape == (cfg.policy.max_steps, 3)
    assert len(kinds) == 6


def test_same_seed_same_episode_and_different_seed_differs():
    a, b = sample_episode(GenerationConfig(seed=3), 7), sample_episode(GenerationConfig(seed=3), 7)
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    c = sample_episode(GenerationConfig(seed=4), 7)
    assert not np.array_equal(a.actions, c.actions)


def test_pivot_arc_turns_the_gripper_about_the_pivot_vertex():
    cfg = GenerationConfig(policy={"noise_translation": 0.0, "noise_rotation": 0.0})
    e = next(
        sample_episode(cfg, i) for i in range(10) if sample_episode(cfg, i).primitive == "pivot"
    )
    pivot = e.vertices_world(e.block_pose0)[e.pivot_vertex]
    poses = e.ee_pose0 + np.vstack([np.zeros(3), np.cumsum(e.actions, 0)])
    k = cfg.policy.press_steps
    radii = np.linalg.norm(poses[k:, :2] - pivot, axis=1)
    np.testing.assert_allclose(radii, radii[0], rtol=1e-9)  # an arc about the pivot
    assert poses[-1, 2] < poses[k, 2]  # clockwise: the block tips away from the tool


def test_config_errors_name_the_field_and_range():
    with pytest.raises(ConfigError, match=r"sim\.backend .*known: mujoco, drake, warp"):
        parse_config(GenerationConfig, {"sim": {"backend": "bullet"}})
    with pytest.raises(
        ConfigError, match=r"unknown config field `scene\.mas`.*did you mean `scene\.mass`"
    ):
        parse_config(GenerationConfig, {"scene": {"mas": [0.3, 0.4]}})
    with pytest.raises(ConfigError, match=r"`tool\.poissons_ratio` = 0\.7.*allowed: lt 0\.5"):
        parse_config(GenerationConfig, {"tool": {"poissons_ratio": 0.7}})
    with pytest.raises(ConfigError, match=r"scene\.mass must be \[low, high\]"):
        parse_config(GenerationConfig, {"scene": {"mass": [0.5, 0.1]}})


def test_config_file_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[sim\nbackend = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_generation_config(bad)
    with pytest.raises(ConfigError, match="does not exist"):
        load_generation_config(tmp_path / "missing.toml")
