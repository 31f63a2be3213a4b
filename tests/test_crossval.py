"""crossval matrix: ratios and split on known inputs, the config section, and the whole suite
(generate → derive → train → evaluate → agreement → report) on tiny MuJoCo + Drake data,
run twice to check that the second run reuses everything."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from crossval.config import CrossvalConfig
from crossval.matrix import METRICS, build_matrices, crossval_split
from learning.data import split_episodes
from sims.config import ConfigError

TINY_TOML = """\
# the [train] table starts with the tiny model of tests/conftest.py

seed = 0
[tool]
cells = 2
[policy]
max_steps = 6
settle_time = 0.1
[camera]
points = 32
width = 48
height = 36
[generate]
workers = 1
episodes_per_shard = 4
[train]
{tiny_model}
horizon = 2
epochs = 1
batch_size = 16
warmup_steps = 2
log_every = 1000
test_fraction = 0.25
[evaluate]
device = "cpu"
[crossval]
backends = ["mujoco", "drake"]
episodes = 12
agreement_episodes = 2
train_jobs = 2                 # the spawned-process path
[crossval.train]
epochs = 2
"""


def _result(scale: float) -> dict:
    """A minimal `learning.evaluate` result whose every error is `scale` (Rigid: 0.5)."""
    hm, steps = {}, {}
    for m in METRICS:
        for method in (m.method, m.baseline):
            if method:
                value = 0.5 if method in ("rigid", "cqp_true_inputs") else scale
                hm.setdefault(m.metric, {})[method] = {"mean": value, "std": 0.1}
                steps.setdefault(m.metric, {})[method] = {"mean": [value, value]}
    return {"horizon_mean": hm, "steps": steps, "windows": 7}


def check_heatmap(m: dict, png) -> None:
    """The heat map of matrix `m` draws its values (+ the baseline row), masked where a cell
    has none, and the PNG is that figure: its size, and each cell's colour over a block of
    pixels."""
    import matplotlib.pyplot as plt
    from matplotlib.image import imread

    from crossval.report import HEATMAP_DPI, heatmap_figure

    fig = heatmap_figure(m)
    (image,) = fig.axes[0].images
    rows = m["values"] + ([m["baseline"]["values"]] if m.get("baseline") else [])
    want = np.array([[np.nan if v is None else v for v in r] for r in rows], float)
    drawn = image.get_array()
    np.testing.assert_array_equal(np.ma.getmaskarray(drawn), np.isnan(want))
    np.testing.assert_allclose(drawn.filled(np.nan), want)
    pixels = imread(png)
    w, h = fig.get_size_inches() * HEATMAP_DPI
    assert pixels.shape[:2] == (round(h), round(w))
    cell_area = pixels.shape[0] * pixels.shape[1] / (4 * want.size)  # a cell: well over this
    for v in want[np.isfinite(want)]:
        colour = np.array(image.cmap(image.norm(v)))
        hits = (np.abs(pixels - colour).max(-1) < 1.5 / 255).sum()
        assert hits > cell_area / 10, (m["label"], v, hits)
    plt.close(fig)


def test_matrix_ratios_diagonal_and_baseline(tmp_path):
    errors = {
        ("a", "a"): 1.0,
        ("a", "b"): 6.0,
        ("b", "a"): 3.0,
        ("b", "b"): 2.0,
        ("mix", "a"): 1.5,
        ("mix", "b"): 2.0,
    }
    results = {k: _result(v) for k, v in errors.items()}
    results[("b", "a")] = None  # a test set without windows: an empty cell
    mats = build_matrices(results, ["a", "b", "mix"], ["a", "b"])
    assert set(mats) == {m.key for m in METRICS}
    m = mats["position_mm"]
    assert np.array(m["values"], float).shape == (3, 2)
    assert m["diagonal"] == [1.0, 2.0]
    # ratio = error of the row's model on the column / the column's in-domain error
    assert m["ratio"] == [[1.0, 3.0], [None, 1.0], [1.5, 1.0]]
    assert m["geomean_transfer_ratio"] == pytest.approx(3.0)
    assert m["geomean_mix_ratio"] == pytest.approx(np.sqrt(1.5))
    assert m["baseline"]["name"] == "Rigid" and m["baseline"]["values"] == [0.5, 0.5]
    assert mats["tool_force_n"]["baseline"] is None
    assert np.array(m["per_step"][0][0]).shape == (2,)
    # the heat maps draw these matrices, the empty cell included
    from crossval.report import plot_heatmaps

    paths = plot_heatmaps({"matrices": mats}, tmp_path)
    assert [p.name for p in paths] == [f"heatmap-{m.key}.png" for m in METRICS]
    for key, png in zip(mats, paths, strict=True):
        check_heatmap(mats[key], png)


def test_split_by_index_ignores_rejections_and_keeps_twins_together():
    s = crossval_split(40, 0.25, 3)
    assert len(s["test"]) == 10 and not set(s["test"]) & set(s["trainval"])
    assert sorted(s["test"] + s["trainval"]) == list(range(40))
    assert crossval_split(40, 0.25, 3) == s
    # A mixed dataset holds each episode index once per backend: copies share a split.
    twins = split_episodes(list(range(20)) * 2, 0.2, 0.2, 0)
    assert twins == split_episodes(range(20), 0.2, 0.2, 0)
    assert sum(len(v) for v in twins.values()) == 20


def test_config_section():
    from drc.config import load_config

    cfg = load_config(None, {"crossval.train": {"epochs": 3}, "crossval.backends": ["drake"]})
    assert cfg.crossval.train == {"epochs": 3} and cfg.crossval.models == ("drake",)
    assert CrossvalConfig().models == ("mujoco", "drake", "mix")
    assert CrossvalConfig(mix=False).models == ("mujoco", "drake")
    three = CrossvalConfig(backends=("mujoco", "drake", "warp"), mix_of=("drake", "warp"))
    assert three.models == ("mujoco", "drake", "warp", "mix")
    assert three.mix_columns == ("drake", "warp")
    assert CrossvalConfig().mix_columns == ("mujoco", "drake")
    for bad, words in (
        ({"crossval.mix_of": ["drake", "warp"]}, r"not columns: \['warp'\]"),
        ({"crossval.mix_of": ["drake", "drake"]}, "two or more different"),
        ({"crossval.train": {"epoch": 3}}, "crossval.train.epochs"),
        ({"crossval.train": {"dataset": "x"}}, "set by crossval"),
        ({"crossval.backends": ["mujoco", "mujoco"]}, "repeats"),
        ({"crossval.backends": ["bullet"]}, "not known"),
    ):
        with pytest.raises(ConfigError, match=words):
            load_config(None, bad)


def test_variants_swap_simulator_options_only(tmp_path):
    """A variant's dataset is the one `drc generate` makes with its options file: same
    digest; the plain backend's digest ignores the variants; bad variants are refused by
    name."""
    from crossval.matrix import Plan, column_settings
    from drc.config import load_config
    from sims.config import load_generation_config
    from sims.store import config_digest

    calibrated = tmp_path / "calibrated.toml"
    calibrated.write_text(
        '[sim]\nbackend = "mujoco"\n[sim.mujoco]\nyoungs_scale = 0.8\nimpratio = 12.0\n'
    )
    variants = {
        "mujoco_calibrated": {"backend": "mujoco", "options_from": str(calibrated)},
        "mujoco_soft": {"backend": "mujoco", "options": {"youngs_scale": 0.5}},
    }
    over = {
        "crossval.backends": ["drake", "mujoco", "mujoco_calibrated", "mujoco_soft"],
        "crossval.variants": variants,
        "sim.mujoco.impratio": 20.0,  # the run's own [sim.mujoco]: used by "mujoco" alone
        "crossval.out": str(tmp_path / "run"),
    }
    plan = Plan.of(load_config(None, over))
    digest = {
        b: config_digest(plan.generation(b).model_dump(mode="json"))
        for b in over["crossval.backends"]
    }

    def generated(path, extra):
        cfg = load_generation_config(path, {**extra, "sim.backend": "mujoco"})
        return config_digest(cfg.model_dump(mode="json"))

    assert digest["mujoco_calibrated"] == generated(calibrated, {})
    assert plan.generation("mujoco_calibrated").sim.mujoco.impratio == 12.0
    assert digest["mujoco_soft"] == generated(None, {"sim.mujoco.youngs_scale": 0.5})
    assert digest["mujoco"] == generated(None, {"sim.mujoco.impratio": 20.0})
    assert digest["drake"] == config_digest(
        load_generation_config(None, {"sim.backend": "drake"}).model_dump(mode="json")
    )
    assert str(plan.generation("mujoco_soft").generate.out).endswith("data/mujoco_soft")
    assert column_settings(plan, "mujoco_soft") == {
        "backend": "mujoco",
        "device": "cpu",
        "variant": True,
        "options": {"youngs_scale": 0.5},
    }
    assert column_settings(plan, "mujoco")["options"] == {"impratio": 20.0}
    for bad, words in (
        ({"mujoco": {"backend": "mujoco"}}, "not a backend's name"),
        ({"Soft": {"backend": "mujoco"}}, "lower-case"),
        ({"soft": {"backend": "bullet"}}, "not known"),
        ({"soft": {"backend": "mujoco", "options": {"youngs": 1.0}}}, "youngs"),
        ({"soft": {"backend": "mujoco", "options": {"youngs_scale": -1.0}}}, "youngs_scale"),
        ({"soft": {"backend": "mujoco", "options_from": str(tmp_path / "none.toml")}}, "none.toml"),
    ):
        with pytest.raises(ConfigError, match=words):
            load_config(None, {"crossval.variants": bad})
    with pytest.raises(ConfigError, match="variants: mujoco_calibrated, mujoco_soft"):
        load_config(None, {**over, "crossval.backends": ["drake", "mujoco_stiff"]})


@pytest.mark.slow
def test_crossval_mujoco_drake_tiny(tmp_path, tiny_model):
    pytest.importorskip("mujoco")
    pytest.importorskip("pydrake")
    pytest.importorskip("torch")
    from crossval.matrix import run_crossval
    from drc.cli import main
    from drc.config import load_config
    from learning.checkpoint import load_checkpoint
    from sims.store import Dataset

    toml = tmp_path / "crossval.toml"
    out = tmp_path / "out"
    toml.write_text(TINY_TOML.replace("{tiny_model}", tiny_model.toml()))
    cfg = load_config(toml, {"crossval.out": str(out)})
    report = run_crossval(cfg, log=lambda s: None)

    models, backends = ["mujoco", "drake", "mix"], ["mujoco", "drake"]
    assert report["models"] == models and report["backends"] == backends
    assert not report["reused"]
    for m in METRICS:
        mat = report["matrices"][m.key]
        values = np.array(mat["values"], float)
        assert values.shape == (3, 2) and np.isfinite(values).all(), m.key
        assert all(d is not None and d > 0 for d in mat["diagonal"])
        assert mat["ratio"][0][0] == mat["ratio"][1][1] == 1.0
        check_heatmap(mat, out / f"heatmap-{m.key}.png")
    assert report["matrices"]["position_mm"]["baseline"]["name"] == "Rigid"
    for name in (
        "crossval.json",
        "crossval.md",
        "config.json",
        "run.json",
        "agreement/agreement.json",
        "agreement/agreement.md",
    ):
        assert (out / name).is_file(), name
    run = json.loads((out / "run.json").read_text())
    assert run["seeds"] == {"generation": 0, "train": 0, "split": 0}
    assert run["train"]["mix"]["epochs"] == 2 and "torch" in run["versions"]
    assert json.loads((out / "config.json").read_text())["crossval"]["episodes"] == 12

    # The same test episodes on every backend, absent from every training set (mix too).
    test = report["split"]["test"]
    assert len(test) == 3
    for b in backends:
        held = [e.metadata["index"] for e in Dataset(out / "data" / f"{b}-test").episodes([])]
        assert held == test
    for name in models:
        train_idx = {m["index"] for m in Dataset(out / "data" / f"{name}-trainval").metadata()}
        assert not train_idx & set(test)
        split = load_checkpoint(out / "models" / name / "best.pt")["split"]
        assert split["test"] == [] and not set(split["train"]) & set(split["val"])
        assert not (set(split["train"]) | set(split["val"])) & set(test)
    mix = Dataset(out / "data" / "mix-trainval").info
    assert mix["counts"]["ok"] == sum(report["training_sets"][b]["ok"] for b in backends)
    agree = json.loads((out / "agreement" / "agreement.json").read_text())
    assert agree["indices"] == test[:2] and agree["pairs"]["mujoco|drake"]["episodes_compared"]
    assert "mujoco / drake" in (out / "crossval.md").read_text()

    # Second run through the CLI: every dataset, checkpoint and evaluation is reused.
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("models/*/*.pt")}
    stamps |= {p: p.stat().st_mtime_ns for p in out.glob("eval/*/eval.json")}
    stamps |= {p: p.stat().st_mtime_ns for p in out.glob("data/*/data/*.h5")}
    time.sleep(0.01)
    assert main(["crossval", "--config", str(toml), "--out", str(out)]) == 0
    again = json.loads((out / "crossval.json").read_text())
    assert again["reused"]
    assert {r["status"] for r in again["stages"] if r["stage"] != "agreement"} == {"reused"}
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert again["matrices"]["position_mm"]["values"] == report["matrices"]["position_mm"]["values"]

    # A changed [train] setting retrains and re-evaluates; the datasets are still reused.
    assert (
        main(
            [
                "crossval",
                "--config",
                str(toml),
                "--out",
                str(out),
                "--set",
                "crossval.train.epochs=3",
                "--set",
                "crossval.train_jobs=1",  # the in-process path
            ]
        )
        == 0
    )
    third = {
        (r["stage"], r["name"]): r["status"]
        for r in json.loads((out / "crossval.json").read_text())["stages"]
    }
    assert {s for (stage, _), s in third.items() if stage in ("generate", "derive")} == {"reused"}
    assert {s for (stage, _), s in third.items() if stage in ("train", "evaluate")} == {"ran"}
    assert load_checkpoint(out / "models" / "mix" / "last.pt")["epoch"] == 3
