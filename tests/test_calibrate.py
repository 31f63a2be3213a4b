"""`drc calibrate`: the loss, the refusals, the time-step floor of MuJoCo's time constants,
and a tiny real calibration (MuJoCo fitted to Drake: two parameters, two fit episodes, one
choose and one report episode of another seed) that lowers the loss, chooses on the choose
set, resumes, reuses the cached reference and writes a config that loads and generates."""

from __future__ import annotations

import json

import numpy as np
import pytest

from crossval.calibration.loss import loss
from crossval.calibration.run import make_plan
from drc.config import load_config
from sims.config import ConfigError, load_generation_config
from sims.fittable import FITTABLE, Parameter, check_bounds, resolve_params, with_values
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


def test_refusals_name_the_field_and_what_is_allowed():
    cfg = load_generation_config(None, TINY_SCENE)
    with pytest.raises(ConfigError, match="cannot be calibrated; calibrated backends: mujoco"):
        resolve_params("drake", None)
    with pytest.raises(ConfigError, match=r"unknown mujoco parameter.*stiffnes.*known: youngs"):
        resolve_params("mujoco", ["youngs_scale", "stiffnes"])
    for backend, table in FITTABLE.items():  # the declared bounds are all allowed
        check_bounds(with_values(cfg, {"sim.backend": backend}), table)
        # an option left at None searches from the value it stands for
        assert table["poissons_ratio"].current(cfg) == cfg.tool.poissons_ratio
    wild = {"youngs_scale": Parameter("sim.mujoco.youngs_scale", 0.5, 9.0, True, "")}
    with pytest.raises(ConfigError, match=r"youngs_scale: bound 9.0 .*allowed: le 4.0"):
        check_bounds(cfg, wild)
    with pytest.raises(ConfigError, match=r"calibrate\.backend and calibrate\.reference are both"):
        load_config(None, {"calibrate.reference": "mujoco"})
    with pytest.raises(ConfigError, match=r"calibrate\.reference 'bullet' is not known; known: mu"):
        load_config(None, {"calibrate.reference": "bullet"})
    overlap = load_config(None, {"calibrate.choose.first_episode": 1010})
    with pytest.raises(ConfigError, match=r"calibrate.fit and calibrate.choose share episodes"):
        overlap.calibrate.sets(overlap.seed)
    same_seed = load_config(None, {"calibrate.report.seed": 0})
    with pytest.raises(
        ConfigError, match=r"calibrate\.report\.seed 0 is a seed fit or choose uses"
    ):
        same_seed.calibrate.sets(same_seed.seed)
    with pytest.raises(ConfigError, match=r"calibrate\.start\.backend 'warp' is not calibrate"):
        load_config(None, {"calibrate.start.backend": "warp"})
    few = load_config(None, {**TINY_SCENE, "calibrate.fit.episodes": 4})
    with pytest.raises(
        ConfigError, match=r"calibrate.fit: episodes 1000..1003 miss pivot/triangle, push/triangle"
    ):
        make_plan(few, few.calibrate)


def test_the_search_may_start_from_another_setting(tmp_path):
    """`[calibrate.start]` replaces the run's [sim.mujoco] (as a compared setting does), with
    its `options` over the file's: here an earlier fit's section at another time step."""
    earlier = tmp_path / "earlier.toml"
    earlier.write_text("[sim.mujoco]\nyoungs_scale = 0.8\nimpratio = 12.0\n")
    cfg = load_config(
        None,
        {
            "sim.mujoco.damping": 0.05,  # the run's own section: not the start
            "calibrate.start.backend": "mujoco",
            "calibrate.start.options_from": str(earlier),
            "calibrate.start.options.dt": 0.002,
            "calibrate.cache": str(tmp_path / "ref"),
        },
    )
    o = make_plan(cfg, cfg.calibrate).cfg.sim.mujoco
    assert (o.youngs_scale, o.impratio, o.dt, o.damping) == (0.8, 12.0, 0.002, 0.01)


def test_time_constants_start_at_twice_the_time_step():
    """MuJoCo raises a contact time constant below 2 dt to 2 dt: at dt 5 ms the 2 ms default
    simulates as 10 ms, and the search's range starts there, as wide (log) as at 1 ms."""
    cfg = load_generation_config(None, {"sim.mujoco.dt": 0.005})
    (p,) = resolve_params("mujoco", ["tool_timeconst"], cfg).values()
    assert p.low == pytest.approx(0.01) and p.high == pytest.approx(0.1)
    assert p.current(cfg) == pytest.approx(0.01) and p.to_unit(p.current(cfg)) == 0.0
    default = resolve_params("mujoco", ["tool_timeconst"], load_generation_config())
    assert default["tool_timeconst"] == FITTABLE["mujoco"]["tool_timeconst"]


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


def test_episodes_split_over_workers_give_the_same_labels():
    pytest.importorskip("mujoco")
    from crossval.calibration.episodes import EpisodeRunner, run_episodes

    cfg = load_generation_config(None, TINY_SCENE)
    alone = run_episodes(cfg, [0, 1, 2])
    with EpisodeRunner(workers=2) as runner:
        split = runner(cfg, [0, 1, 2])
    assert list(split) == [0, 1, 2]
    for i in alone:
        assert alone[i].keys() == split[i].keys()
        for key in alone[i]:
            np.testing.assert_array_equal(alone[i][key], split[i][key], err_msg=key)


TINY_SETS = {
    "scene.shapes": ["rectangle"],  # 2 kinds (push, pivot): 2 fit episodes hold them all
    "calibrate.fit.episodes": 2,
    "calibrate.choose.episodes": 1,
    "calibrate.report.episodes": 1,
    "calibrate.params": ["youngs_scale", "tool_timeconst"],
    "calibrate.candidates": 2,
    "calibrate.press": False,
    "calibrate.compare.defaults.backend": "mujoco",
}
"""The protocol at its smallest: 2 fit, 1 choose and 1 report episode (seed 1), one compared
setting (MuJoCo's defaults)."""


@pytest.mark.parametrize("change", ["physics revision", "step schema"])
def test_a_physics_revision_or_schema_change_misses_the_label_cache(tmp_path, monkeypatch, change):
    """Labels cached before the backend's physics revision (`sims.store.BACKEND_PHYSICS`) or
    the step schema changes are not served after it: the key changes and the episode is
    simulated again. Until then the key is the config's digest (the one reports show)."""
    pytest.importorskip("mujoco")
    import sims.schema
    import sims.store
    from crossval.calibration.cache import LabelCache
    from sims.jsonio import write_json

    cfg = load_generation_config(None, TINY_SCENE)
    stale = LabelCache(tmp_path, cfg)
    assert stale.digest == sims.store.config_digest(cfg.model_dump(mode="json"))
    write_json(stale.dir / "00000000.rejected.json", {"index": 0})  # the old physics' label
    assert stale.get([0]) == {0: None}
    if change == "physics revision":
        bumped = {
            **sims.store.BACKEND_PHYSICS,
            "mujoco": 1 + sims.store.BACKEND_PHYSICS.get("mujoco", 0),
        }
        monkeypatch.setattr(sims.store, "BACKEND_PHYSICS", bumped)
    else:
        monkeypatch.setattr(sims.schema, "SCHEMA_VERSION", "1.1")
    fresh = LabelCache(tmp_path, cfg)
    assert fresh.digest != stale.digest
    steps = fresh.get([0])[0]
    assert steps is not None and len(steps["time"]) > 1  # simulated, not the stale label
    assert stale.get([0]) == {0: None}  # the old directory is left as it was


def test_the_calibrated_configs_data_folder_names_the_run():
    """`generate.out` of the written config: runs/calibrated-<run>/data, <run> the name of
    calibrate.out (the backend's name before it where it does not start with it), not the
    config file's name."""
    from crossval.calibration.config import CalibrateConfig

    def data_out(**fields):
        return CalibrateConfig(backend="mujoco", **fields).data_out()

    assert data_out() == "runs/calibrated-mujoco/data"  # out: runs/calibration/mujoco
    run = {"out": "/work/runs/calib/mujoco-2ms", "config_out": "/x/mujoco-2ms/calibrated.toml"}
    assert data_out(**run) == "runs/calibrated-mujoco-2ms/data"
    assert data_out(out="runs/tries/first/") == "runs/calibrated-mujoco-first/data"
    assert CalibrateConfig(backend="warp").data_out() == "runs/calibrated-warp/data"


def test_the_committed_calibrated_configs_load_with_their_provenance():
    """configs/calibrated/*.toml (the configs in use) and the calibrated configs the reports
    keep under docs/results/calibration/ load like any config, with a [calibration] table
    whose fitted names are options their backend can fit; a three-set run's config names its
    data folder after its run directory, and configs/calibrated/mujoco.toml the folder
    configs/calibrate-mujoco.toml's run writes into it."""
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    reports = repo / "docs" / "results" / "calibration"
    paths = sorted((repo / "configs" / "calibrated").glob("*.toml"))
    paths += sorted(reports.glob("**/calibrated*.toml"))
    assert {"mujoco.toml", "warp.toml"} <= {p.name for p in paths}
    for path in paths:
        cfg = load_config(path)
        assert cfg.calibration is not None, path
        assert set(cfg.calibration.fitted) <= set(FITTABLE[cfg.sim.backend]), path
        if path.parent.parent == reports:  # docs/results/calibration/<run>/calibrated.toml
            assert cfg.generate.out == f"runs/calibrated-{path.parent.name}/data", path
    run = load_config(repo / "configs" / "calibrate-mujoco.toml").calibrate
    assert run.config_path() == Path("configs/calibrated/mujoco.toml")
    assert load_config(repo / run.config_path()).generate.out == run.data_out()


def test_tiny_calibration_lowers_the_loss_and_writes_a_config_that_loads(tmp_path, capsys):
    pytest.importorskip("mujoco")
    pytest.importorskip("pydrake")
    pytest.importorskip("cma")
    from drc.cli import main

    out, config_out, cache = tmp_path / "run", tmp_path / "calibrated.toml", tmp_path / "ref"
    sets = {
        **TINY_SCENE,
        **TINY_SETS,
        "calibrate.cache": str(cache),
        "sim.mujoco.youngs_scale": DETUNED_YOUNGS_SCALE,
    }
    args = ["calibrate", "--backend", "mujoco", "--out", str(out), "--config-out", str(config_out)]
    args += [a for k, v in sets.items() for a in ("--set", f"{k}={json.dumps(v)}")]
    assert main([*args, "--set", "calibrate.max_evaluations=7"]) == 0
    report = json.loads((out / "calibration.json").read_text())
    (search,) = report["search"]["starts"]
    assert search["loss_best"] < search["loss_start"]
    assert report["params"]["youngs_scale"]["default"] == DETUNED_YOUNGS_SCALE
    assert report["sets"]["fit"]["episodes"] == [1000, 1001]
    assert report["sets"]["fit"]["kinds"] == {"push/rectangle": 1, "pivot/rectangle": 1}
    assert report["sets"]["choose"]["episodes"] == [2000]
    assert (report["sets"]["report"]["seed"], report["sets"]["report"]["episodes"]) == (1, [0])
    # the choose set picks: the candidate of least choose loss, the start among them
    cands = report["candidates"]
    assert cands[0]["label"] == "start" and len(cands) >= 2
    assert report["chosen"] == min(cands, key=lambda c: c["choose_loss"])["label"]
    chosen = next(c for c in cands if c["label"] == report["chosen"])
    assert report["params"]["youngs_scale"]["fitted"] == chosen["values"]["youngs_scale"]
    # the start, the result and the compared setting on every set; the start's fit-set loss
    # is the search's first evaluation (the same episodes, run again)
    for name in ("fit", "choose", "report"):
        assert set(report["agreement"][name]) == {"start", "fitted", "defaults"}
    assert report["agreement"]["fit"]["start"]["loss"] == pytest.approx(search["loss_start"])
    assert {"loss.png", "calibration.md", "config.json", "start-0"} <= {
        p.name for p in out.iterdir()
    }
    assert "report set (another seed; seen by neither)" in (out / "calibration.md").read_text()
    recorded = json.loads((out / "config.json").read_text())
    assert recorded["generate"]["out"] == load_config(config_out).generate.out  # one record
    digests = {s["reference_digest"] for s in report["sets"].values()}
    assert len(digests) == 2  # seed 0 (fit, choose) and seed 1 (report)
    stored = {p: p.stat().st_mtime_ns for p in cache.glob("*/*.npz")}
    assert sum(p.parent.name in digests for p in stored) == 4  # the reference's episodes
    assert len(stored) == 8  # and the compared setting's, kept for the next run

    # resumed: the log goes on from where it stopped, the reference and the compared
    # setting come from the cache
    log = out / "start-0" / "evaluations.jsonl"
    first = log.read_text().splitlines()
    assert main([*args, "--set", f"calibrate.max_evaluations={len(first) + 1}"]) == 0
    again = log.read_text().splitlines()
    assert again[: len(first)] == first and len(again) > len(first)
    assert {p: p.stat().st_mtime_ns for p in cache.glob("*/*.npz")} == stored

    # another search in the same calibrate.out is refused, naming what differs
    capsys.readouterr()
    assert (
        main([*args, "--set", "calibrate.fit.episodes=4", "--set", "scene.shapes=['rectangle']"])
        == 2
    )
    assert "holds a search with episodes [1000, 1001]" in capsys.readouterr().err
    # a flag of the old command line says how to migrate
    assert main(["calibrate", "--episodes", "3"]) == 2
    assert "--episodes → --set calibrate.fit.episodes" in capsys.readouterr().err

    # the calibrated config (of the resumed run) loads like any config, with its typed
    # provenance, and generates
    report = json.loads((out / "calibration.json").read_text())
    cfg = load_config(config_out)
    fitted = report["params"]
    assert cfg.sim.backend == "mujoco"
    assert cfg.sim.mujoco.youngs_scale == pytest.approx(fitted["youngs_scale"]["fitted"])
    assert cfg.sim.mujoco.tool_solref[0] == pytest.approx(fitted["tool_timeconst"]["fitted"])
    assert cfg.tool.cells == TINY_SCENE["tool.cells"]
    assert cfg.generate.out == f"runs/calibrated-mujoco-{out.name}/data"
    prov = cfg.calibration
    assert prov.reference == "drake" and prov.chosen == report["chosen"]
    assert prov.fit.episodes == [1000, 1001] and prov.report.seed == 1
    assert prov.report.fitted[0] == pytest.approx(
        report["agreement"]["report"]["fitted"]["position_mm"]["mean"], abs=1e-6
    )
    data = tmp_path / "data"
    generate = ["generate", "--config", str(config_out), "--episodes", "1", "--workers", "1"]
    assert main([*generate, "--out", str(data)]) == 0
    assert (data / "meta" / "info.json").exists()
