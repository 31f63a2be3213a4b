"""The paper-scale chain (docs/results/paper-scale/run.sh) end to end at a tiny size: fast
MuJoCo data, the Drake test set, training, both evaluations, tracking on Drake and the
summary; a rerun resumes every stage instead of redoing it. And configs/paper-scale.toml
holds the paper's constants."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from drc.config import load_config

pytest.importorskip("mujoco", reason="the fast path of the chain is the MuJoCo backend")
pytest.importorskip("pydrake", reason="the chain's reference test set and plant are Drake")
pytest.importorskip("torch", reason="the chain trains a model")

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "docs" / "results" / "paper-scale" / "run.sh"
STAGES = ["data", "drake_test", "train", "eval_same", "eval_drake", "track"]
TINY = {
    "CONFIG": "configs/quickstart.toml",  # the 2-core model: the chain, not the paper's model
    "EPISODES": "24",
    "DRAKE_EPISODES": "2",
    "EPOCHS": "1",
    "TRIALS": "1",
    "WORKERS": "2",
    "DEVICE": "cpu",
}
CHAIN_TIMEOUT = 900  # s: about a minute here; generous for a loaded 2-core machine


def run_chain(run: Path, **extra: str) -> subprocess.CompletedProcess:
    bin_dir = str(Path(sys.executable).parent)  # drc and python3 of this environment
    env = {
        **os.environ,
        **TINY,
        **extra,
        "RUN": str(run),
        "PATH": os.pathsep.join([bin_dir, os.environ.get("PATH", "")]),
        "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
    }
    return subprocess.run(
        ["bash", str(SCRIPT)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=CHAIN_TIMEOUT,
    )


def test_the_chain_runs_split_between_machines_summarizes_and_resumes(tmp_path):
    """The first half as a GPU machine runs it (drc as a module), the second as a CPU machine
    with Drake does; then the whole chain again, which redoes nothing."""
    run = tmp_path / "run"
    gpu_half = run_chain(run, STAGES="data train eval_same", DRC=f"{sys.executable} -m drc")
    assert gpu_half.returncode == 0, gpu_half.stderr[-3000:]
    assert not (run / "data" / "drake-test").exists()  # a stage outside STAGES is not run
    assert not (run / "summary.json").exists()
    first = run_chain(run, STAGES="drake_test eval_drake track summary")
    assert first.returncode == 0, first.stderr[-3000:]
    summary = json.loads((run / "summary.json").read_text())
    counts = summary["counts"]
    ok = counts["fast_data"]["ok"]
    assert counts["fast_data"]["episodes"] == int(TINY["EPISODES"])
    assert sum(counts["split_episodes"].values()) == ok
    assert counts["windows"]["train"] > 0 and counts["windows"]["val"] > 0
    assert counts["drake_test"]["episodes"] == int(TINY["DRAKE_EPISODES"])
    assert counts["paper"]["train_transitions"] == 262_780
    for tested_on in ("same", "drake"):
        row = summary["evaluation"][tested_on]
        assert all(v >= 0 for v in row.values()), row
    assert summary["tracking"]["trials"] == int(TINY["TRIALS"])
    assert sorted(summary["stage_seconds"]) == sorted(STAGES)
    assert all(len(hosts) == 1 for hosts in summary["stage_hosts"].values())
    assert "| training episodes |" in (run / "summary.md").read_text()
    targets = summary["targets_on_drake"]  # one verdict per paper target, on Drake's set
    assert [t["target"] for t in targets] == [
        "position",
        "rotation",
        "tool point",
        "tool force",
        "env force (CQP)",
    ]
    drake = summary["evaluation"]["drake"]
    assert targets[0]["bound"] == 1.0  # mm, Sec. V
    assert targets[0]["met"] == (drake["position_mm"] < 1.0)
    assert summary["training"]["model"]["cloud_points"] > 0

    again = run_chain(run)
    assert again.returncode == 0, again.stderr[-3000:]
    for stage in ("eval_same", "eval_drake", "track"):
        assert f"== {stage}: done" in again.stdout, again.stdout
    assert "resumed" in again.stdout + again.stderr  # training continues from last.pt
    manifest = json.loads((run / "data" / "fast" / "meta" / "info.json").read_text())
    assert manifest["last_run"]["shards_written"] == 0  # the data was kept, not remade


def test_a_failed_stage_is_timed_and_stops_the_chain(tmp_path):
    """A stage that fails (here: training on a dataset that does not exist) keeps its time and
    exit status in times.jsonl, and no later stage runs on a missing checkpoint."""
    run = tmp_path / "run"
    failed = run_chain(run, STAGES="train eval_same")
    assert failed.returncode != 0
    times = [json.loads(line) for line in (run / "times.jsonl").read_text().splitlines()]
    assert [(t["stage"], t["exit"] != 0) for t in times] == [("train", True)]


def test_an_unknown_stage_is_refused_before_anything_runs(tmp_path):
    run = tmp_path / "run"
    refused = run_chain(run, STAGES="data trian")
    assert refused.returncode == 2
    assert "STAGES holds 'trian'" in refused.stderr and "eval_drake" in refused.stderr
    assert not run.exists()  # no stage ran, not even the valid one


def test_a_directory_without_a_run_is_refused_and_left_alone(tmp_path, capsys):
    from drc.paper_summary import main

    assert main([str(tmp_path / "typo")]) == 2
    assert "holds no paper-scale run" in capsys.readouterr().err
    assert not (tmp_path / "typo").exists()


@pytest.mark.parametrize("name", ["paper-scale.toml", "paper-scale-cpu.toml"])
def test_the_paper_scale_configs_hold_the_papers_constants(name):
    cfg = load_config(REPO / "configs" / name)
    t = cfg.train
    assert t.windows_per_epoch == 262_780  # the paper's transitions an epoch (Sec. V)
    assert t.stratify  # the paper's 500 + 500 test episodes per class
    assert (t.horizon, t.alpha, t.beta, t.gamma, t.zeta) == (4, 1.0, 1.0, 0.1, 1e-3)
    assert t.epochs == 50
    assert round(36_000 * t.val_fraction) == round(36_000 * t.test_fraction) == 3_000
    # half the √-scaled rate of the default 1e-3 at batch 64: the full one diverged in epoch 14
    assert t.lr == pytest.approx(0.5 * 1e-3 * (t.batch_size / 64) ** 0.5)
