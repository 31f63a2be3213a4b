"""Simulator agreement report: the difference measures on known arrays, and a tiny run of
identical episodes on MuJoCo and Drake."""

import json

import numpy as np
import pytest

from crossval.agreement import episode_differences, markdown, summarize
from sims.config import load_generation_config
from sims.scene import MAX_VERTICES


def _steps(n: int, pose: np.ndarray, tool_force: np.ndarray, contact: bool = True):
    env = np.zeros((n, MAX_VERTICES, 2))
    env[:, 0] = [0.0, 1.0]
    return {
        "time": np.arange(n) * 0.05,
        "block_pose": np.tile(pose, (n, 1)),
        "tool_force": np.tile(tool_force, (n, 1)),
        "env_force": env,
        "tool_in_contact": np.full(n, contact),
        "vertex_contact": env[..., 1] > 0,
    }


def test_differences_of_known_episodes():
    a = _steps(5, np.array([0.0, 0.04, 0.0]), np.array([1.0, 0.0]))
    b = _steps(3, np.array([0.003, 0.044, np.deg2rad(2.0)]), np.array([1.0, 0.5]), contact=False)
    b["env_force"][:, 1] = [0.3, 0.4]
    b["vertex_contact"] = b["env_force"][..., 1] > 0
    d = episode_differences(a, b)
    assert d["common_steps"] == 3 and (d["steps_a"], d["steps_b"]) == (5, 3)
    np.testing.assert_allclose(d["position_mm"], 5.0)
    np.testing.assert_allclose(d["rotation_deg"], 2.0)
    np.testing.assert_allclose(d["tool_force_n"], 0.5)
    np.testing.assert_allclose(d["env_force_n"], 0.5)
    s = summarize([d])
    assert s["tool_contact_differs_fraction"] == 1.0
    assert s["vertex_contact_differs_fraction"] == 1.0
    assert s["final_position_mm"]["max"] == pytest.approx(5.0)
    # Angles wrap: 359° and 1° differ by 2°.
    b["block_pose"][:, 2] = np.deg2rad(359.0)
    a["block_pose"][:, 2] = np.deg2rad(1.0)
    np.testing.assert_allclose(episode_differences(a, b)["rotation_deg"], 2.0)


def test_agreement_mujoco_drake_tiny(tmp_path):
    pytest.importorskip("mujoco")
    pytest.importorskip("pydrake")
    from crossval.agreement import run_agreement

    cfg = load_generation_config(
        None,
        {
            "policy.max_steps": 3,
            "policy.settle_time": 0.05,
            "tool.cells": 2,
            "camera.points": 32,
        },
    )
    report = run_agreement(cfg, ["mujoco", "drake"], 2, tmp_path)
    files = {p.name for p in tmp_path.iterdir()}
    assert {"agreement.json", "agreement.md", "config.json"} <= files
    on_disk = json.loads((tmp_path / "agreement.json").read_text())
    assert on_disk["backends"] == ["mujoco", "drake"]
    pair = on_disk["pairs"]["mujoco|drake"]
    assert pair["episodes_compared"] == 2
    groups = pair["groups"]
    assert {"all", "push", "pivot", "rectangle", "push/rectangle"} <= set(groups)
    # Identical scripts on two simulators: the block ends within millimetres of each other.
    assert groups["all"]["position_mm"]["max"] < 5.0
    assert groups["all"]["rotation_deg"]["max"] < 3.0
    assert groups["all"]["steps_a"] == groups["all"]["steps_b"] == 8
    for name in ("mujoco", "drake"):
        assert on_disk["per_backend"][name]["episodes_ok"] == 2
        assert on_disk["per_backend"][name]["versions"]
    assert "mujoco vs drake" in markdown(report)
