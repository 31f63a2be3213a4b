"""`drc crossval`: train on each simulator (and on their mix), test on each, and report every
metric as a train × test matrix next to the simulators' own disagreement on the same episodes.

Stages, each resumable and reused when its inputs did not change (`crossval.out` = OUT):

1. **generate** OUT/data/<backend>: `sims.generate.generate` with the generation sections of
   the config, `sim.backend` = backend, `generate.episodes` = `crossval.episodes`. Episode i
   is `sample_episode(cfg, i)` on every backend (same seed, shape, parameters, actions;
   checked on the stored metadata). Reused when the manifest's `config_digest` and episode
   count match; otherwise `generate` resumes or refuses a foreign directory.
2. **split** by episode index over *all* indices 0..N−1 (rejections do not move it):
   `learning.data.split_episodes(range(N), 0, train.test_fraction, train.split_seed)` gives
   the test episodes, the rest train + validate. With `crossval.common_test` the test set is
   the test episodes every backend kept, so each test column holds the same episodes.
3. **derive** datasets through the real store writer (`sims.store.write_shard` +
   `assemble_manifest`): OUT/data/<backend>-trainval (the non-test episodes), OUT/data/
   <backend>-test, and OUT/data/mix-trainval (the union of the trainval sets of the
   `crossval.mix_of` columns, default all; an episode index appears once per backend and
   `split_episodes` keeps its copies together). The test episodes are physically absent from
   every training dataset, so no model — the mix included — can train or select on them.
   Normalization statistics come from the training episodes only (the trainval dataset holds
   no other). A derived dataset's digest hashes its role, its sources' shard checksums and its
   episode list; a matching one is reused.
4. **train** OUT/models/<model>: `learning.train.train` with the `[train]` section (+
   `crossval.train`), the trainval dataset, `test_fraction` = 0 and `val_fraction` rescaled to
   the same share of all episodes. Reused when OUT/models/<model>/crossval.json records the
   same resolved train config and dataset digest and its checkpoint exists; resumed from
   last.pt when an unfinished run with the same config is there; retrained otherwise.
   With `crossval.train_jobs` > 1 that many models train at once, each in a spawned
   process (every model has its own directory, so the results do not depend on it).
5. **evaluate** OUT/eval/<model>-on-<backend>: `learning.evaluate.evaluate` on the backend's
   test dataset (split "all"); reused when the checkpoint's SHA-256, the dataset digest and
   the evaluate settings match.
6. **agreement** OUT/agreement: `crossval.agreement`'s measures on the first
   `crossval.agreement_episodes` test episodes, computed from the stored test labels (the
   very labels the models are scored on), so nothing is simulated twice.
7. **report** OUT/crossval.json, crossval.md, heatmap-<metric>.png, config.json (resolved
   config), run.json (versions, seeds, split, per-stage status and seconds).

Each stage's step is in `crossval.stages`; the agreement from stored labels is
`crossval.agreement.stored_agreement`; this module plans a run (`Plan`), drives the stages
and assembles the matrices and the report.

Transfer ratio of a cell (model A, test backend B) = error(A on B) / error(B on B): the
error of the model trained on A divided by the in-domain error of the test column.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from crossval.agreement import stored_agreement
from crossval.config import CrossvalRunConfig
from crossval.stages import (
    MIX,
    Layout,
    Stages,
    check_same_specs,
    crossval_split,
    derive_dataset,
    ensure_dataset,
    evaluate_model,
    generation_config,
    resolved_evaluate_config,
    resolved_train_config,
    train_models,
)
from learning.config import EvaluateConfig, TrainConfig
from sims.config import BACKENDS, GenerationConfig
from sims.jsonio import write_json, write_text
from sims.store import (
    Dataset,
)

REPORT_VERSION = 1


@dataclass(frozen=True)
class Metric:
    """One matrix: `evaluate`'s horizon mean of (metric, method), with an optional baseline
    that depends on the test set only (Rigid, CQP on true inputs)."""

    key: str
    metric: str
    method: str
    label: str
    unit: str
    baseline: str = ""
    baseline_label: str = ""


METRICS = (
    Metric("position_mm", "position_mm", "model", "block position", "mm", "rigid", "Rigid"),
    Metric("rotation_deg", "rotation_deg", "model", "block rotation", "deg", "rigid", "Rigid"),
    Metric("tool_point_mm", "tool_point_mm", "model", "tool point", "mm"),
    Metric("tool_force_n", "tool_force_n", "model", "tool force", "N"),
    Metric(
        "env_force_n",
        "env_force_n",
        "cqp",
        "env force (CQP)",
        "N",
        "cqp_true_inputs",
        "CQP, true inputs",
    ),
    Metric("env_force_mlp_n", "env_force_n", "mlp", "env force (MLP head)", "N"),
)


# ----------------------------------------------------------------------------- matrices
def _value(result: dict[str, Any] | None, metric: str, method: str) -> tuple[Any, Any, list]:
    if result is None:
        return None, None, []
    hm = result["horizon_mean"][metric][method]
    return hm["mean"], hm["std"], list(result["steps"][metric][method]["mean"])


def _ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or not b > 0:
        return None
    return a / b


def build_matrices(
    results: dict[tuple[str, str], dict[str, Any] | None],
    models: Sequence[str],
    backends: Sequence[str],
) -> dict[str, Any]:
    """Train × test matrices of every metric from `evaluate` results keyed (model, backend):
    values (horizon mean), std, per-step means, transfer ratios against the column's
    in-domain cell, the diagonal, and the test-set-only baseline (Rigid, CQP true inputs)."""
    out: dict[str, Any] = {}
    for m in METRICS:
        values, std, steps, windows = [], [], [], []
        for row in models:
            cells = [_value(results.get((row, col)), m.metric, m.method) for col in backends]
            values.append([c[0] for c in cells])
            std.append([c[1] for c in cells])
            steps.append([c[2] for c in cells])
            windows.append([(results.get((row, col)) or {}).get("windows") for col in backends])
        diagonal = [
            values[list(models).index(col)][j] if col in models else None
            for j, col in enumerate(backends)
        ]
        ratio = [[_ratio(v, diagonal[j]) for j, v in enumerate(r)] for r in values]
        off = [
            math.log(ratio[i][j])
            for i, row in enumerate(models)
            for j, col in enumerate(backends)
            if row in backends and row != col and ratio[i][j]
        ]
        mix = [
            math.log(ratio[i][j])
            for i, row in enumerate(models)
            if row == MIX
            for j in range(len(backends))
            if ratio[i][j]
        ]
        entry: dict[str, Any] = {
            "metric": m.metric,
            "method": m.method,
            "label": m.label,
            "unit": m.unit,
            "rows": list(models),
            "cols": list(backends),
            "values": values,
            "std": std,
            "per_step": steps,
            "windows": windows,
            "diagonal": diagonal,
            "ratio": ratio,
            "geomean_transfer_ratio": math.exp(np.mean(off)) if off else None,
            "geomean_mix_ratio": math.exp(np.mean(mix)) if mix else None,
            "baseline": None,
        }
        if m.baseline:
            base = []
            for col in backends:
                found = [
                    _value(results.get((row, col)), m.metric, m.baseline)[0]
                    for row in models
                    if results.get((row, col)) is not None
                ]
                base.append(found[0] if found else None)
            entry["baseline"] = {"name": m.baseline_label, "method": m.baseline, "values": base}
        out[m.key] = entry
    return out


# ----------------------------------------------------------------------------- driver
def _versions(infos: dict[str, dict[str, Any]]) -> dict[str, Any]:
    from learning.runinfo import versions

    out = versions()
    out["backends"] = {b: i.get("backend_versions", {}) for b, i in infos.items()}
    return out


@dataclass
class Plan:
    """What a run does, fixed from the config before any stage runs."""

    cfg: CrossvalRunConfig
    lay: Layout
    train: TrainConfig
    """`[train]` with `crossval.train` applied (dataset, out and fractions set per model)."""
    evaluate: EvaluateConfig
    """`[evaluate]` with `crossval.evaluate` applied."""
    split: dict[str, list[int]]
    """`crossval_split` of all episode indices: trainval and test."""

    @classmethod
    def of(cls, cfg: CrossvalRunConfig) -> Plan:
        tc = resolved_train_config(cfg)
        split = crossval_split(cfg.crossval.episodes, tc.test_fraction, tc.split_seed)
        if not split["test"]:
            raise ValueError("train.test_fraction = 0 leaves no test episodes to cross-validate on")
        lay = Layout(Path(cfg.crossval.out))
        return cls(cfg, lay, tc, resolved_evaluate_config(cfg), split)

    @property
    def val_share(self) -> float:
        """`train.val_fraction` as a share of the trainval episodes."""
        return self.train.val_fraction / (1.0 - self.train.test_fraction)

    def generation(self, backend: str) -> GenerationConfig:
        cx = self.cfg.crossval
        return generation_config(
            self.cfg,
            cx.simulator(backend),
            cx.episodes,
            self.lay.data(backend),
            cx.generate,
            cx.variants.get(backend),
        )

    def training(self, name: str) -> TrainConfig:
        """The train config of model `name`: its trainval dataset, no test split, the
        validation share of all episodes kept."""
        update = {
            "dataset": str(self.lay.trainval(name)),
            "out": str(self.lay.model(name)),
            "test_fraction": 0.0,
            "val_fraction": self.val_share,
        }
        return self.train.model_copy(update=update)


def common_test_episodes(plan: Plan) -> list[int]:
    """The test episodes (checked to be the same specifications on every backend); with
    `crossval.common_test` only those every backend kept."""
    cx = plan.cfg.crossval
    metas = {b: Dataset(plan.lay.data(b)).metadata() for b in cx.backends}
    check_same_specs(metas)
    ok = {b: {m["index"] for m in metas[b] if m["status"] == "ok"} for b in cx.backends}
    test = plan.split["test"]
    if cx.common_test:
        test = [i for i in test if all(i in ok[b] for b in cx.backends)]
    if not test:
        raise ValueError("no test episode was kept by every backend; generate more episodes")
    return test


def derive_datasets(
    plan: Plan, test: list[int], stages: Stages
) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, Any]]]:
    """The trainval dataset of every model and the test dataset of every backend (manifests),
    checked to share no test episode."""
    cx, lay, trainval_ids = plan.cfg.crossval, plan.lay, plan.split["trainval"]
    trainval, tests = {}, {}
    for b in cx.backends:
        trainval[b] = derive_dataset(
            "trainval", [lay.data(b)], trainval_ids, lay.trainval(b), stages
        )
        tests[b] = derive_dataset("test", [lay.data(b)], test, lay.test(b), stages)
    if MIX in cx.models:
        sources = [lay.data(b) for b in cx.mix_columns]
        trainval[MIX] = derive_dataset("trainval", sources, trainval_ids, lay.trainval(MIX), stages)
    leaks = {
        name: sorted(set(i["derived"]["episodes"]) & set(plan.split["test"]))
        for name, i in trainval.items()
    }
    if any(leaks.values()):
        raise RuntimeError(f"test episodes in a training dataset: {leaks}")
    return trainval, tests


def run_crossval(
    cfg: CrossvalRunConfig, progress: bool = False, log: Callable[[str], None] = print
) -> dict[str, Any]:
    """Run (or resume) the whole cross-validation per `cfg` (a `CrossvalRunConfig`, e.g. a
    `drc.config.Config`): the plan, then each stage (reused when its inputs did not change),
    then the report. Writes everything under `cfg.crossval.out` and returns the report
    (crossval.json's content)."""
    started = time.perf_counter()
    plan = Plan.of(cfg)
    cx, lay = cfg.crossval, plan.lay
    lay.root.mkdir(parents=True, exist_ok=True)
    stages = Stages(log)

    infos = {b: ensure_dataset(plan.generation(b), stages, progress, b) for b in cx.backends}
    test = common_test_episodes(plan)
    trainval, tests = derive_datasets(plan, test, stages)
    jobs = {n: (plan.training(n), trainval[n]["config_digest"]) for n in cx.models}
    checkpoints = train_models(cfg, jobs, cx.train_jobs, stages, log)
    results = {
        (m, b): evaluate_model(
            checkpoints[m],
            lay.test(b),
            tests[b]["config_digest"],
            lay.eval(m, b),
            plan.evaluate,
            f"{m}-on-{b}",
            stages,
            log,
        )
        for m in cx.models
        for b in cx.backends
    }
    agreement = None
    if cx.agreement_episodes and len(cx.backends) > 1:
        t0 = time.perf_counter()
        test_dirs = {b: lay.test(b) for b in cx.backends}
        agreement = stored_agreement(cfg, test_dirs, test[: cx.agreement_episodes], lay.agreement)
        stages.add("agreement", "+".join(cx.backends), "ran", t0, episodes=agreement["episodes"])

    report = build_report(plan, infos, test, trainval, tests, checkpoints, results, agreement)
    report["stages"] = stages.records
    report["reused"] = all(
        r["status"] == "reused" for r in stages.records if r["stage"] != "agreement"
    )
    write_report(plan, report, infos, jobs, started)
    return report


def column_settings(plan: Plan, name: str) -> dict[str, Any]:
    """What column `name` runs: its backend, `sim.device` and the options of its
    `[sim.<backend>]` that differ from the defaults."""
    g = plan.generation(name)
    backend = g.sim.backend
    options = getattr(g.sim, backend).model_dump(mode="json")
    defaults = BACKENDS[backend].options().model_dump(mode="json")
    return {
        "backend": backend,
        "device": g.sim.device,
        "variant": name in plan.cfg.crossval.variants,
        "options": {k: v for k, v in options.items() if defaults.get(k) != v},
    }


def build_report(
    plan: Plan,
    infos: dict[str, dict[str, Any]],
    test: list[int],
    trainval: dict[str, dict[str, Any]],
    tests: dict[str, dict[str, Any]],
    checkpoints: dict[str, Path],
    results: dict[tuple[str, str], dict[str, Any] | None],
    agreement: dict[str, Any] | None,
) -> dict[str, Any]:
    """crossval.json's content but for the stages, figures and seconds."""
    cx, lay, tc = plan.cfg.crossval, plan.lay, plan.train
    return {
        "report_version": REPORT_VERSION,
        "backends": list(cx.backends),
        "models": list(cx.models),
        "mix_of": list(cx.mix_columns) if MIX in cx.models else None,
        "episodes_per_backend": cx.episodes,
        "seeds": {"generation": plan.cfg.seed, "train": tc.seed, "split": tc.split_seed},
        "split": {
            "test_fraction": tc.test_fraction,
            "val_share_of_trainval": plan.val_share,
            "common_test": cx.common_test,
            "test": test,
            "test_split_all": plan.split["test"],
            "trainval": plan.split["trainval"],
        },
        "columns": {b: column_settings(plan, b) for b in cx.backends},
        "datasets": {
            b: {
                "dataset": str(lay.data(b)),
                "config_digest": infos[b]["config_digest"],
                "counts": {
                    k: v for k, v in infos[b]["counts"].items() if k != "ok_by_primitive_shape"
                },
                "test": str(lay.test(b)),
                "test_ok": tests[b]["counts"]["ok"],
            }
            for b in cx.backends
        },
        "training_sets": {
            n: {
                "dataset": str(lay.trainval(n)),
                "ok": i["counts"]["ok"],
                "steps": i["counts"]["steps"],
            }
            for n, i in trainval.items()
        },
        "checkpoints": {n: str(p) for n, p in checkpoints.items()},
        "evaluations": {
            f"{m}-on-{b}": None
            if r is None
            else {
                "dir": str(lay.eval(m, b)),
                "windows": r["windows"],
                "episodes": r["episodes"],
                "horizon": r["horizon"],
            }
            for (m, b), r in results.items()
        },
        "matrices": build_matrices(results, cx.models, cx.backends),
        "agreement": agreement and _agreement_summary(agreement, lay.agreement),
    }


def _agreement_summary(agreement: dict[str, Any], where: Path) -> dict[str, Any]:
    """The agreement report's pooled differences per pair of backends, for crossval.json."""
    return {
        "dir": str(where),
        "indices": agreement["indices"],
        "pairs": {
            k: {
                "a": p["a"],
                "b": p["b"],
                "episodes_compared": p["episodes_compared"],
                "all": p["groups"]["all"],
            }
            for k, p in agreement["pairs"].items()
        },
    }


def write_report(
    plan: Plan,
    report: dict[str, Any],
    infos: dict[str, dict[str, Any]],
    jobs: dict[str, tuple[TrainConfig, str]],
    started: float,
) -> None:
    """config.json, the heat maps, crossval.json, crossval.md and run.json under the run's
    root; adds `figures` and `seconds` to `report`."""
    from crossval.report import markdown, plot_heatmaps

    root = plan.lay.root
    write_json(root / "config.json", plan.cfg)
    report["figures"] = [p.name for p in plot_heatmaps(report, root)]
    report["seconds"] = time.perf_counter() - started
    write_json(root / "crossval.json", report)
    write_text(root / "crossval.md", markdown(report))
    run = {
        "command": sys.argv,
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "seconds": report["seconds"],
        "seeds": report["seeds"],
        "versions": _versions(infos),
        "generation_digests": {b: i["config_digest"] for b, i in infos.items()},
        "train": {name: tc for name, (tc, _) in jobs.items()},
        "evaluate": plan.evaluate,
        "split": report["split"],
        "stages": report["stages"],
    }
    write_json(root / "run.json", run)
