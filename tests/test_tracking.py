"""tracking/controller.py (`drc track`): the greedy pivot force-tracking controller of paper
Sec. VI-C in closed loop on MuJoCo, with a tiny checkpoint trained through the real training
code on a synthetic dataset (`quick_checkpoint`, tests/conftest.py). The controller's choices
are recomputed independently through the evaluation path (`build_windows` →
`predict_windows` → `contactqp.solve_batch`)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("mujoco")

from contactqp import solve_batch  # noqa: E402
from learning.data import build_windows, read_episodes  # noqa: E402
from learning.evaluate import predict_windows  # noqa: E402
from learning.predict import observation_inputs, predict_one_step  # noqa: E402
from sims.policies import contact_face  # noqa: E402
from sims.scene import MAX_VERTICES  # noqa: E402
from sims.store import Episode  # noqa: E402
from tracking.config import TrackConfig  # noqa: E402
from tracking.controller import (  # noqa: E402
    arc_actions,
    candidate_distances,
    config_mismatch,
    episode_metadata,
    run_tracking,
    trial_config,
    trial_specs,
)

TRACK = {"trials": 1, "arc_steps": 3, "samples": 5, "d_step": 0.001, "arc": 0.03}
TOL = 1e-5
"""N, m: agreement of recomputed predictions (float32 model, float64 elsewhere)."""


@pytest.fixture(scope="module")
def model(quick_checkpoint):
    from learning.checkpoint import load_model

    return load_model(quick_checkpoint)


@pytest.fixture(scope="module")
def cfg(tiny_config, quick_checkpoint, tmp_path_factory):
    from drc.config import Config

    gen = tiny_config("mujoco")
    out = tmp_path_factory.mktemp("track")
    return Config.model_validate(
        {
            **gen.model_dump(),
            "track": {**TRACK, "checkpoint": str(quick_checkpoint), "out": str(out)},
        }
    )


@pytest.fixture(scope="module")
def tracked(cfg, backend_for):
    return run_tracking(cfg, backend=backend_for(cfg), log=lambda s: None)


def test_config_section_and_no_torch_import():
    code = (
        "import sys; from drc.config import load_config; "
        "c = load_config(None, {'track.trials': 2, 'track.d_range': [-0.01, 0.002]}); "
        "assert c.track.trials == 2 and c.track.target_offset == 1.5; "
        "assert 'torch' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
    from drc.config import load_config
    from sims.config import ConfigError

    with pytest.raises(ConfigError, match=r"track\.d_range"):
        load_config(None, {"track.d_range": [0.001, 0.002]})
    with pytest.raises(ConfigError, match=r"track\.samples"):
        load_config(None, {"track.samples": 0})


def test_arc_actions_set_distance_and_turn_about_pivot():
    ee = np.array([0.02, 0.11, -0.05])
    pivot = np.array([0.07, 0.0])
    d = np.array([0.10, 0.12, 0.125])
    a = arc_actions(ee, pivot, d, -0.01)
    new = ee[None] + a
    np.testing.assert_allclose(np.linalg.norm(new[:, :2] - pivot, axis=1), d, atol=1e-12)
    phi0 = np.arctan2(*(ee[:2] - pivot)[::-1])
    phi = np.arctan2(new[:, 1] - pivot[1], new[:, 0] - pivot[0])
    np.testing.assert_allclose(phi - phi0, -0.01, atol=1e-12)
    np.testing.assert_allclose(a[:, 2], -0.01)
    tc = TrackConfig(samples=5, d_step=0.001, d_range=(-0.0008, 0.0))
    np.testing.assert_allclose(candidate_distances(0.1, 0.1, tc), [0.0992, 0.0995, 0.1, 0.1, 0.1])


def test_trial_blocks_tip_rather_than_slide(cfg):
    specs = trial_specs(cfg, TrackConfig(trials=2))
    assert len({s.index for s in specs}) == 2
    for s in specs:
        v = s.vertices_world(s.block_pose0)
        assert s.primitive == "pivot" and s.shape == "rectangle"
        ground = v[:, 1] <= v[:, 1].min() + 1e-9
        assert s.pivot_vertex == int(np.argmax(np.where(ground, v[:, 0], -np.inf)))
        lever = v[s.pivot_vertex, 0] - s.block_pose0[0]
        assert s.mu_ground > lever / contact_face(s.ee_pose0, s.tool.size).centre[1]


def test_one_step_prediction_matches_evaluation_rollout(quick_dataset, model):
    """learning.predict gives what learning.evaluate.predict_windows gives at step 1."""
    net, norm, ckpt = model
    ch = float(ckpt["train"]["contact_height"])
    _, eps = read_episodes(quick_dataset)
    ws = build_windows(eps, 1, norm, ch)
    pred = predict_windows(net, ws, norm, 1)
    a = ws.arrays
    for w in range(0, len(ws), 5):
        s = ws.starts[w]
        ep = eps[a["episode"][s]]
        t = s - int(np.flatnonzero(a["episode"] == a["episode"][s])[0])
        inputs = observation_inputs(ep.metadata, {k: v[t] for k, v in ep.steps.items()}, norm, ch)
        for k, v in inputs.items():
            np.testing.assert_array_equal(v, a[k][s])
        one = predict_one_step(
            net, norm, inputs, a["ee_pose"][s], a["block_pose"][s], a["action_world"][s][None]
        )
        for k in ("block_pose", "tool_point", "tool_force"):
            np.testing.assert_allclose(one[k][0], pred[k][w, 1], atol=TOL)


def _independent_totals(net, norm, contact_height, spec, row, actions, rho):
    """Predicted total env force per candidate, through the evaluation path: one 2-step
    episode per candidate → build_windows → predict_windows → contacts → solve_batch."""
    meta = episode_metadata(spec)
    eps = []
    for act in actions:
        steps = {k: np.stack([np.asarray(v), np.asarray(v)]) for k, v in row.items()}
        steps["action"] = np.stack([act, np.zeros(3)])
        steps["ee_pose"][1] = row["ee_pose"] + act
        steps["tool_in_contact"][:] = True
        eps.append(Episode(meta, steps))
    ws = build_windows(eps, 1, norm, contact_height)
    assert len(ws) == len(actions)
    p = predict_windows(net, ws, norm, 1)
    pose = p["block_pose"][:, 1]
    verts = np.zeros((len(actions), MAX_VERTICES, 2))
    verts[:, : spec.num_vertices] = [spec.vertices_world(q) for q in pose]
    mask = (verts[..., 1] <= contact_height) & (np.arange(MAX_VERTICES) < spec.num_vertices)
    res = solve_batch(
        pose[:, :2],
        spec.mass,
        spec.mu_ground,
        p["tool_point"][:, 1],
        p["tool_force"][:, 1],
        verts,
        mask,
        gravity=spec.gravity,
        relaxed=True,
        rho=rho,
    )
    forces = np.where(mask[..., None], np.nan_to_num(res.forces), 0.0)
    return np.linalg.norm(forces.sum(1), axis=-1)


def test_controller_picks_the_candidate_closest_to_the_target(tracked, cfg, model):
    net, norm, ckpt = model
    tc = cfg.track
    ch = float(ckpt["train"]["contact_height"])
    (trial,) = tracked["trials"]
    spec = trial_specs(cfg, tc)[0]
    assert trial["index"] == spec.index
    assert trial["target"] == pytest.approx(spec.mass * spec.gravity + tc.target_offset)
    run = trial["controller"]
    assert run["status"] == "ok" and len(run["steps"]) == tc.arc_steps
    pivot, d0 = np.asarray(run["pivot"]), run["d0"]
    spread = []
    for k, step in enumerate(run["steps"]):
        row = step["_observation"]
        ee = row["ee_pose"]
        d_prev = np.linalg.norm(ee[:2] - pivot)
        ds = np.asarray(step["candidates_d"])
        assert len(ds) == tc.samples
        assert np.all(np.abs(ds - d_prev) <= tc.d_step + 1e-12)
        assert np.all((ds >= d0 + tc.d_range[0] - 1e-12) & (ds <= d0 + tc.d_range[1] + 1e-12))
        nxt = ee[None] + step["_actions"]
        np.testing.assert_allclose(np.linalg.norm(nxt[:, :2] - pivot, axis=1), ds, atol=1e-12)
        total = _independent_totals(net, norm, ch, spec, row, step["_actions"], tc.rho)
        np.testing.assert_allclose(step["predicted_total"], total, atol=TOL)
        spread.append(np.ptp(total))
        score = np.abs(total - trial["target"])
        assert score[step["chosen"]] <= score.min() + TOL
        # the executed action is the chosen candidate's: the gripper went where it said
        np.testing.assert_allclose(step["ee_pose"], nxt[step["chosen"]], atol=1e-6)
        assert step["d"] == pytest.approx(ds[step["chosen"]])
        assert step["error"] == pytest.approx(abs(step["measured"] - trial["target"]))
        if k + 1 < len(run["steps"]):  # the next observation is the state this step reached
            np.testing.assert_allclose(
                run["steps"][k + 1]["_observation"]["ee_pose"], step["ee_pose"]
            )
    assert max(spread) > 1e-4, "the candidates' predicted forces should differ"


def test_baseline_keeps_d_and_starts_alike(tracked, cfg):
    (trial,) = tracked["trials"]
    base, ctrl = trial["baseline"], trial["controller"]
    assert base["status"] == "ok" and len(base["steps"]) == cfg.track.arc_steps
    assert base["d0"] == pytest.approx(ctrl["d0"], abs=1e-9)  # same start, same press
    assert base["press_force"] == pytest.approx(ctrl["press_force"], abs=1e-6)
    pivot = np.asarray(base["pivot"])
    for s in base["steps"]:
        assert s["d"] == base["d0"]
        assert np.linalg.norm(s["ee_pose"][:2] - pivot) == pytest.approx(base["d0"], abs=1e-6)
    assert "chosen" not in base["steps"][0]


def test_report_files(tracked, cfg):
    from pathlib import Path

    out = Path(cfg.track.out)
    data = json.loads((out / "track.json").read_text())
    assert (out / "track.png").stat().st_size > 0
    s = data["summary"]
    for method in ("controller", "baseline"):
        per_trial = s[method]["per_trial"]
        assert len(per_trial) == 1 and len(s[method]["per_step"]) == cfg.track.arc_steps
        errs = [st["error"] for st in data["trials"][0][method]["steps"]]
        assert per_trial[0] == pytest.approx(np.mean(errs))
        assert s[method]["mean_abs_error"] == pytest.approx(np.mean(errs))
    assert "_observation" not in data["trials"][0]["controller"]["steps"][0]
    assert "prediction_bias" in data["trials"][0]["summary"]["controller"]


def test_cli_track(cfg, quick_checkpoint, tmp_path):
    from drc.cli import main

    toml = tmp_path / "track.toml"
    toml.write_text(
        "[tool]\ncells = 2\n[policy]\nmax_steps = 4\nsettle_time = 0.1\n"
        "[camera]\npoints = 32\nwidth = 48\nheight = 36\n"
        "[track]\narc_steps = 1\nsamples = 3\n"
    )
    out = tmp_path / "cli"
    assert (
        main(
            [
                "track",
                "--config",
                str(toml),
                "--checkpoint",
                str(quick_checkpoint),
                "--backend",
                "mujoco",
                "--trials",
                "1",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    data = json.loads((out / "track.json").read_text())
    assert data["backend"] == "mujoco" and len(data["trials"]) == 1
    assert trial_config(cfg, cfg.track).seed == cfg.track.seed


def test_press_target_is_the_force_after_the_press(cfg, backend_for, tmp_path):
    """track.target = "press": ν = the force measured after the press + target_offset, the
    same ν for the controller and the baseline, every error measured against it."""
    tc = cfg.track.model_copy(update={"target": "press", "target_offset": 0.2, "out": ""})
    result = run_tracking(cfg, tc=tc, backend=backend_for(cfg), log=lambda s: None)
    (trial,) = result["trials"]
    ctrl, base = trial["controller"], trial["baseline"]
    assert trial["target"] == pytest.approx(ctrl["press_force"] + 0.2)
    assert ctrl["target"] == base["target"] == trial["target"]
    for run in (ctrl, base):
        assert run["status"] == "ok"
        for step in run["steps"]:
            assert step["error"] == pytest.approx(abs(step["measured"] - trial["target"]))
    share = result["summary"]["controller"]["at_d_limit"]
    assert share == pytest.approx(trial["summary"]["controller"]["at_d_limit"])


def test_training_data_mismatch_reads_plain_and_derived_manifests(cfg, backend_for):
    """The trials' backend settings are compared with the training data's, whether the
    dataset is a generated one (settings flat) or derived by crossval (settings by backend)."""
    from sims.jsonio import jsonable

    backend = backend_for(cfg)
    ours = jsonable(backend.settings())
    plain = {
        "backend": backend.name,
        "backend_settings": ours,
        "config": cfg.model_dump(mode="json"),
    }
    derived = {**plain, "backend_settings": {backend.name: ours}, "derived": {"role": "trainval"}}
    assert config_mismatch(cfg, plain, backend) == []
    assert config_mismatch(cfg, derived, backend) == []
    key = next(iter(ours))
    changed = {**derived, "backend_settings": {backend.name: {**ours, key: "other"}}}
    assert config_mismatch(cfg, changed, backend) == [f"backend settings ({key})"]
    other = {**plain, "backend": "drake"}
    assert config_mismatch(cfg, other, backend) == [f"backend (drake → {backend.name})"]
