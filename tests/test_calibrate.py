"""`drc calibrate`: the loss, the refusals, and a tiny real calibration (MuJoCo fitted to
Drake: two parameters, two episodes) that lowers the loss, resumes, reuses the cached
reference and writes a config that loads and generates."""

from __future__ import annotations

import json

import numpy as np
import pytest

from crossval.calibrate import (
    PARAMETERS,
    Parameter,
    check_bounds,
    loss,
    resolve_params,
    run_calibration,
    with_values,
)
from sims.config import ConfigError, load_generation_config
from sims.scene import MAX_VERTICES

TINY_SCENE = {
    "tool.cells": 2,  # the coarsest tool that bends (27 nodes)
    "policy.max_steps": 4,
    "policy.settle_time": 0.1,
}
"""An episode of a few control steps on a 2-cell tool: well under a second on every backend."""
DETUNED_YOUNGS_SCALE = 1.5
"""The tiny search starts from a MuJoCo tool 1.5× stiffer than the tool's E: a loss the two
parameters can clearly lower, whatever the few evaluations try."""


def _steps(n: int, x: float, force: float) -> dict[str, np.ndarray]:
    env = np.zeros((n, MAX_VERTICES, 2))
    env[:, 0] = [0.0, 3.0]
    return {
        "time": np.arange(n) * 0.05,
        "block_pose": np.tile([x, 0.04, 0.0], (n, 1)),
        "tool_force": np.tile([force, 0.0], (n, 1)),
        "tool_point": np.tile([x - 0.03, 0.04], (n, 1)),
        "env_force": env,
        "tool_in_contact": np.ones(n, bool),
        "vertex_contact": env[..., 1] > 0,
    }


def test_loss_of_known_episodes():
    ref = {0: _steps(4, 0.0, 1.0), 1: _steps(4, 0.0, 1.0), 2: None}
    assert loss(ref, {0: _steps(4, 0.0, 1.0), 1: _steps(4, 0.0, 1.0)})[0] == 0.0
    # 2 mm off (2 / 1 mm), 0.1 N off (1 / 0.1 N), the tool point 2 mm off (0.5 · 2 / 2 mm)
    value, terms = loss(ref, {0: _steps(4, 0.002, 1.1), 1: _steps(4, 0.002, 1.1)})
    assert terms["position_mm"] == pytest.approx(2.0)
    assert value == pytest.approx(2.0 + 1.0 + 0.5)
    # a rejected episode costs REJECTION_PENALTY × its share; the reference's rejects not
    value, terms = loss(ref, {0: _steps(4, 0.0, 1.0), 1: None, 2: _steps(4, 0.0, 1.0)})
    assert terms["rejected_fraction"] == 0.5 and value == pytest.approx(10.0)
    # ending early is not free: 2 of 4 steps missing
    assert loss(ref, {0: _steps(2, 0.0, 1.0), 1: _steps(4, 0.0, 1.0)})[0] == pytest.approx(0.5)


def test_refusals_name_the_field_and_what_is_allowed(tmp_path):
    cfg = load_generation_config(None, TINY_SCENE)
    with pytest.raises(ConfigError, match="cannot be calibrated; calibrated backends: mujoco"):
        resolve_params("drake", None)
    with pytest.raises(ConfigError, match=r"unknown mujoco parameter.*stiffnes.*known: youngs"):
        resolve_params("mujoco", ["youngs_scale", "stiffnes"])
    for backend, table in PARAMETERS.items():  # the declared bounds are all allowed
        check_bounds(with_values(cfg, {"sim.backend": backend}), table)
        # an option left at None searches from the value it stands for
        assert table["poissons_ratio"].current(cfg) == cfg.tool.poissons_ratio
    wild = {"youngs_scale": Parameter("sim.mujoco.youngs_scale", 0.5, 9.0, True, "")}
    with pytest.raises(ConfigError, match=r"youngs_scale: bound 9.0 .*allowed: le 4.0"):
        check_bounds(cfg, wild)
    common = dict(out_dir=tmp_path / "o", config_out=tmp_path / "c.toml", cache_dir=tmp_path)
    with pytest.raises(ConfigError, match="--backend and --reference are both 'mujoco'"):
        run_calibration(cfg, "mujoco", "mujoco", 2, **common)
    with pytest.raises(ConfigError, match="--reference 'bullet' is not known; known: mujoco"):
        run_calibration(cfg, "mujoco", "bullet", 2, **common)
    with pytest.raises(ConfigError, match=r"overlap the validation episodes 0\.\.19"):
        run_calibration(cfg, "mujoco", "drake", 2, first_episode=10, **common)


def test_options_at_their_defaults_keep_the_tool_material():
    pytest.importorskip("mujoco")
    from sims.backends.mujoco_flex import build_mjcf
    from sims.scene import sample_episode

    cfg = load_generation_config(None, TINY_SCENE)
    spec = sample_episode(cfg, 0)
    xml = build_mjcf(spec, cfg, 0.001, spec.tool.simulated(cfg.sim.mujoco))
    assert f'young="{spec.tool.youngs_modulus:.17g}"' in xml
    assert f'poisson="{spec.tool.poissons_ratio:.17g}"' in xml
    scaled = with_values(cfg, {"sim.mujoco.youngs_scale": 2.0, "sim.mujoco.poissons_ratio": 0.3})
    xml = build_mjcf(spec, scaled, 0.001, spec.tool.simulated(scaled.sim.mujoco))
    assert f'young="{2 * spec.tool.youngs_modulus:.17g}"' in xml and f'poisson="{0.3:.17g}"' in xml


def test_tiny_calibration_lowers_the_loss_and_writes_a_config_that_loads(tmp_path, capsys):
    pytest.importorskip("mujoco")
    pytest.importorskip("pydrake")
    pytest.importorskip("cma")
    from drc.cli import main
    from drc.config import load_config

    out, config_out, cache = tmp_path / "run", tmp_path / "calibrated.toml", tmp_path / "ref"
    args = [
        "calibrate",
        "--backend",
        "mujoco",
        "--reference",
        "drake",
        "--episodes",
        "2",
        "--first-episode",
        "1000",
        "--validation",
        "1",
        "--params",
        "youngs_scale,tool_timeconst",
        "--no-press",
        "--out",
        str(out),
        "--config-out",
        str(config_out),
        "--cache",
        str(cache),
        *(a for k, v in TINY_SCENE.items() for a in ("--set", f"{k}={v}")),
        "--set",
        f"sim.mujoco.youngs_scale={DETUNED_YOUNGS_SCALE}",
    ]
    assert main([*args, "--max-evaluations", "7"]) == 0
    report = json.loads((out / "calibration.json").read_text())
    c = report["calibration"]
    assert c["loss_after"] < c["loss_before"]
    assert report["params"]["youngs_scale"]["default"] == DETUNED_YOUNGS_SCALE
    assert report["params"]["youngs_scale"]["fitted"] < DETUNED_YOUNGS_SCALE
    assert report["calibration_episodes"] == [1000, 1001] and report["validation_episodes"] == [0]
    assert {"loss.png", "calibration.md", "config.json", "cma.pkl"} <= {
        p.name for p in out.iterdir()
    }
    (ref_dir,) = cache.iterdir()  # one digest; its episodes computed once
    stored = {p.name: p.stat().st_mtime_ns for p in ref_dir.glob("*.npz")}
    assert len(stored) == 3

    # resumed: the log goes on from where it stopped, the reference comes from the cache
    first = (out / "evaluations.jsonl").read_text().splitlines()
    assert main([*args, "--max-evaluations", str(len(first) + 1)]) == 0
    again = (out / "evaluations.jsonl").read_text().splitlines()
    assert again[: len(first)] == first and len(again) > len(first)
    assert {p.name: p.stat().st_mtime_ns for p in ref_dir.glob("*.npz")} == stored

    # another search in the same --out is refused, naming what differs
    other = [a if a != "2" else "3" for a in args]  # --episodes 3
    assert main([*other, "--max-evaluations", "9"]) == 2
    assert "holds a search with episodes [1000, 1001]" in capsys.readouterr().err

    # the calibrated config loads like any config and generates
    cfg = load_config(config_out)
    fitted = json.loads((out / "calibration.json").read_text())["params"]
    assert cfg.sim.backend == "mujoco"
    assert cfg.sim.mujoco.youngs_scale == pytest.approx(fitted["youngs_scale"]["fitted"])
    assert cfg.sim.mujoco.tool_solref[0] == pytest.approx(fitted["tool_timeconst"]["fitted"])
    assert cfg.tool.cells == TINY_SCENE["tool.cells"]
    assert cfg.calibration["reference"] == "drake"
    assert cfg.calibration["calibration_episodes"] == [1000, 1001]
    data = tmp_path / "data"
    assert (
        main(
            [
                "generate",
                "--config",
                str(config_out),
                "--episodes",
                "1",
                "--workers",
                "1",
                "--out",
                str(data),
            ]
        )
        == 0
    )
    assert (data / "meta" / "info.json").exists()
