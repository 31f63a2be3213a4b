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

Transfer ratio of a cell (model A, test backend B) = error(A on B) / error(B on B): the
error of the model trained on A divided by the in-domain error of the test column.
"""

from __future__ import annotations

import json
import math
import os
import platform
import shutil
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
from pydantic import BaseModel

from crossval.config import CrossvalRunConfig, Variant
from learning.config import EvaluateConfig, TrainConfig
from sims.config import BACKENDS, ConfigError, GenerationConfig, parse_config
from sims.jsonio import write_json, write_text
from sims.store import (
    Dataset,
    assemble_manifest,
    backend_settings,
    content_digest,
    digest_matches,
    sha256_file,
    shard_name,
    write_shard,
)

REPORT_VERSION = 1
MIX = "mix"
MARKER = "crossval.json"
"""Stage marker written next to a finished train or evaluate output."""
SPEC_FIELDS = (
    "seed",
    "primitive",
    "shape",
    "shape_params",
    "vertices",
    "num_vertices",
    "mass",
    "com_offset",
    "mu_ground",
    "block_pose0",
    "ee_pose0",
    "actions",
)
"""Episode metadata that must be identical on every backend (the episode specification)."""
AGREEMENT_FIELDS = (
    "time",
    "block_pose",
    "env_force",
    "tool_force",
    "tool_in_contact",
    "vertex_contact",
    "balance_residual",
)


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


# ----------------------------------------------------------------------------- paths
@dataclass(frozen=True)
class Layout:
    """Where every stage writes under `crossval.out`."""

    root: Path

    def data(self, backend: str) -> Path:
        return self.root / "data" / backend

    def trainval(self, name: str) -> Path:
        return self.root / "data" / f"{name}-trainval"

    def test(self, backend: str) -> Path:
        return self.root / "data" / f"{backend}-test"

    def model(self, name: str) -> Path:
        return self.root / "models" / name

    def eval(self, model: str, backend: str) -> Path:
        return self.root / "eval" / f"{model}-on-{backend}"

    @property
    def agreement(self) -> Path:
        return self.root / "agreement"


class Stages:
    """Status and seconds of every stage of one run, for run.json and the report."""

    def __init__(self, log: Callable[[str], None]):
        self.records: list[dict[str, Any]] = []
        self.log = log

    def add(self, stage: str, name: str, status: str, started: float, **extra: Any) -> None:
        rec = {
            "stage": stage,
            "name": name,
            "status": status,
            "seconds": round(time.perf_counter() - started, 3),
            **extra,
        }
        self.records.append(rec)
        self.log(f"[crossval] {stage} {name}: {status} ({rec['seconds']:.1f} s)")


# ----------------------------------------------------------------------------- helpers
def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _matches(found: Any, want: Any) -> bool:
    """Whether a recorded value matches a wanted one: a config (pydantic model) matches a
    record that parses to an equal config (so a field added since at its default, or an older
    spelling of a value, still matches), a predicate says itself, anything else by ==."""
    if isinstance(want, BaseModel):
        try:
            return isinstance(found, dict) and parse_config(type(want), found) == want
        except ConfigError:
            return False
    if callable(want):
        return bool(want(found))
    return found == want


def reusable(path: Path, want: dict[str, Any]) -> dict[str, Any] | None:
    """The JSON record at `path` (a manifest or a stage marker) when it records the inputs
    `want` — so the finished stage it describes can be reused —, else None. Keys may be
    dotted (`counts.episodes`); values are matched by `_matches`."""
    record = _read_json(path)
    if not isinstance(record, dict):
        return None
    for key, value in want.items():
        found: Any = record
        for part in key.split("."):
            found = found.get(part) if isinstance(found, dict) else None
        if not _matches(found, value):
            return None
    return record


def generation_config(
    cfg: GenerationConfig,
    backend: str,
    episodes: int,
    out: Path,
    generate_overrides: dict[str, Any],
    variant: Variant | None = None,
) -> GenerationConfig:
    """The pure generation config of one backend's dataset (only the generation sections, so
    the dataset digest does not depend on the train/evaluate/crossval sections); a `variant`
    replaces `[sim.<its backend>]` (and `sim.device` where it sets one)."""
    data = cfg.model_dump(mode="json", include=set(GenerationConfig.model_fields))
    data["sim"]["backend"] = backend
    if variant is not None:
        data["sim"][backend] = variant.resolved_options()
        if variant.device is not None:
            data["sim"]["device"] = variant.device
    data["generate"].update(generate_overrides)
    data["generate"].update(episodes=episodes, out=str(out))
    return parse_config(GenerationConfig, data)


def resolved_train_config(cfg: CrossvalRunConfig) -> TrainConfig:
    """`[train]` with `crossval.train` applied (dataset/out still to be set per model)."""
    return parse_config(TrainConfig, {**cfg.train.model_dump(mode="json"), **cfg.crossval.train})


def resolved_evaluate_config(cfg: CrossvalRunConfig) -> EvaluateConfig:
    """`[evaluate]` with `crossval.evaluate` applied."""
    return parse_config(
        EvaluateConfig, {**cfg.evaluate.model_dump(mode="json"), **cfg.crossval.evaluate}
    )


def crossval_split(
    num_episodes: int, test_fraction: float, split_seed: int
) -> dict[str, list[int]]:
    """Test and trainval episode indices over all of 0..N−1 (the same for every backend)."""
    from learning.data import split_episodes

    s = split_episodes(range(num_episodes), 0.0, test_fraction, split_seed)
    return {"trainval": sorted(s["train"] + s["val"]), "test": s["test"]}


# ----------------------------------------------------------------------------- datasets
def ensure_dataset(
    gcfg: GenerationConfig, stages: Stages, progress: bool, name: str | None = None
) -> dict[str, Any]:
    """Generate (or resume, or reuse) one backend's dataset (column `name`, default the
    backend's); returns its manifest."""
    from sims.generate import generate, manifest_path

    started = time.perf_counter()
    root = Path(gcfg.generate.out)
    config = gcfg.model_dump(mode="json")
    want = {
        "config_digest": lambda found: digest_matches(found, config),
        "counts.episodes": gcfg.generate.episodes,
    }
    name = name or gcfg.sim.backend
    info = reusable(manifest_path(root), want)
    if info:
        stages.add("generate", name, "reused", started, dataset=str(root))
        return info
    status = "resumed" if (root / "data").is_dir() and any((root / "data").iterdir()) else "ran"
    info = generate(gcfg, progress=progress)
    stages.add(
        "generate",
        name,
        status,
        started,
        dataset=str(root),
        episodes=info["counts"]["episodes"],
        ok=info["counts"]["ok"],
    )
    return info


def check_same_specs(metas: dict[str, list[dict[str, Any]]]) -> None:
    """Raise ValueError unless every backend's episode i has the same specification."""
    names = list(metas)
    ref = {m["index"]: m for m in metas[names[0]]}
    for name in names[1:]:
        if len(metas[name]) != len(ref):
            raise ValueError(f"{name} holds {len(metas[name])} episodes, {names[0]} {len(ref)}")
        for m in metas[name]:
            r = ref.get(m["index"])
            bad = [f for f in SPEC_FIELDS if r is None or r.get(f) != m.get(f)]
            if bad:
                raise ValueError(
                    f"episode {m['index']} differs between {names[0]} and {name} in {bad}: "
                    "the backends did not run the same episode specifications"
                )


@dataclass(frozen=True)
class _Index:
    """What `write_shard` reads from an episode's spec."""

    index: int


def _stored_results(root: Path, keep: set[int]) -> Iterator[Any]:
    """EpisodeResults (ok with steps, rejected with metadata only) of the episodes `keep`."""
    from sims.episode import EpisodeResult

    ds = Dataset(root)
    ok = ds.episodes()
    for m in ds.metadata():
        ep = next(ok) if m["status"] == "ok" else None
        if ep is not None and ep.metadata["index"] != m["index"]:
            raise ValueError(f"{root}: episodes and metadata out of order at {m['index']}")
        if m["index"] in keep:
            yield EpisodeResult(
                _Index(int(m["index"])),
                m["status"],
                m.get("reason", ""),
                ep.steps if ep is not None else None,
                m,
            )


def derive_dataset(
    role: str, sources: Sequence[Path], indices: Sequence[int], out: Path, stages: Stages
) -> dict[str, Any]:
    """Write (or reuse) the dataset of episodes `indices` of every source, in source order,
    through the store writer; returns its manifest."""

    started = time.perf_counter()
    infos = [Dataset(s).info for s in sources]
    keep = sorted(set(int(i) for i in indices))
    digest = content_digest(
        {
            "role": role,
            "episodes": keep,
            "sources": [[i["config_digest"], [s["sha256"] for s in i["shards"]]] for i in infos],
        }
    )
    info = reusable(out / "meta" / "info.json", {"config_digest": digest})
    if info:
        stages.add("derive", out.name, "reused", started)
        return info
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    per_shard = int(infos[0]["config"]["generate"]["episodes_per_shard"])
    k, buf = 0, []
    wanted = set(keep)
    for src in sources:
        for res in _stored_results(Path(src), wanted):
            buf.append(res)
            if len(buf) == per_shard:
                write_shard(tmp / "data" / shard_name(k), k, digest, buf)
                k, buf = k + 1, []
    if buf or k == 0:
        write_shard(tmp / "data" / shard_name(k), k, digest, buf)
        k += 1
    backends = [i["backend"] for i in infos]
    config = json.loads(json.dumps(infos[0]["config"]))
    config["generate"]["out"] = str(out)
    base = {
        "drc_version": infos[0].get("drc_version", ""),
        "backend": "+".join(backends),
        "backend_versions": {k: v for i in infos for k, v in i["backend_versions"].items()},
        "backend_settings": {i["backend"]: i.get("backend_settings", {}) for i in infos},
        "config": config,
        "config_digest": digest,
        "seed": infos[0].get("seed"),
        "derived": {
            "role": role,
            "episodes": keep,
            "sources": [
                {"dataset": str(s), "backend": i["backend"], "config_digest": i["config_digest"]}
                for s, i in zip(sources, infos, strict=True)
            ],
        },
    }
    assemble_manifest(tmp, base, k)
    shutil.rmtree(out, ignore_errors=True)
    os.replace(tmp, out)
    info = Dataset(out).info
    stages.add(
        "derive",
        out.name,
        "ran",
        started,
        episodes=info["counts"]["episodes"],
        ok=info["counts"]["ok"],
    )
    return info


# ----------------------------------------------------------------------------- models
def train_model(
    cfg: CrossvalRunConfig,
    name: str,
    tc: TrainConfig,
    dataset_digest: str,
    stages: Stages,
    log: Callable[[str], None],
) -> Path:
    """Train (or reuse, or resume) one model; returns its best checkpoint."""
    from learning.checkpoint import BEST_NAME, LAST_NAME
    from learning.train import train

    started = time.perf_counter()
    out = Path(tc.out)
    want = {"train": tc, "dataset_digest": dataset_digest}
    marker = reusable(out / MARKER, want)
    if marker and (out / str(marker.get("checkpoint"))).is_file():
        stages.add("train", name, "reused", started, checkpoint=str(out / marker["checkpoint"]))
        return out / marker["checkpoint"]
    (out / MARKER).unlink(missing_ok=True)
    run_cfg = cfg.model_copy(update={"train": tc})
    last = out / LAST_NAME
    same = reusable(out / "config.json", {"train": tc}) and reusable(
        out / "run.json", {"dataset.config_digest": dataset_digest}
    )
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "train.log", "a") as fh:

        def tee(line: str) -> None:
            fh.write(line + "\n")
            fh.flush()
            log(f"[train {name}] {line}")

        if same and last.is_file():
            status = "resumed"
            best = train(run_cfg, resume=last, log=tee)
        else:
            status = "ran"
            for stale in (BEST_NAME, LAST_NAME, "history.json"):  # another config's run
                (out / stale).unlink(missing_ok=True)
            best = train(run_cfg, overwrite=True, log=tee)
    write_json(out / MARKER, {**want, "checkpoint": best.name})
    stages.add("train", name, status, started, checkpoint=str(best))
    return best


def _train_job(
    cfg: CrossvalRunConfig, name: str, tc: TrainConfig, dataset_digest: str
) -> tuple[Path, list[dict[str, Any]]]:
    """One model in a worker process; returns its checkpoint and its stage records."""
    stages = Stages(lambda line: print(line, flush=True))
    best = train_model(cfg, name, tc, dataset_digest, stages, stages.log)
    return best, stages.records


def train_models(
    cfg: CrossvalRunConfig,
    jobs: dict[str, tuple[TrainConfig, str]],
    parallel: int,
    stages: Stages,
    log: Callable[[str], None],
) -> dict[str, Path]:
    """Train (or reuse) every model of `jobs` (name → (train config, dataset digest)),
    `parallel` at a time in spawned processes (1: here, in order); returns name → checkpoint."""
    if parallel <= 1 or len(jobs) <= 1:
        return {n: train_model(cfg, n, tc, d, stages, log) for n, (tc, d) in jobs.items()}
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    log(f"[crossval] training {len(jobs)} models, {min(parallel, len(jobs))} at a time")
    with ProcessPoolExecutor(min(parallel, len(jobs)), mp_context=mp.get_context("spawn")) as ex:
        futures = {n: ex.submit(_train_job, cfg, n, tc, d) for n, (tc, d) in jobs.items()}
        checkpoints = {}
        for name, future in futures.items():
            checkpoints[name], records = future.result()
            stages.records.extend(records)
    return checkpoints


def evaluate_model(
    checkpoint: Path,
    dataset: Path,
    dataset_digest: str,
    out: Path,
    ec: EvaluateConfig,
    name: str,
    stages: Stages,
    log: Callable[[str], None],
) -> dict[str, Any] | None:
    """Evaluate (or reuse) one checkpoint on one test dataset; None when it has no windows."""
    from learning.evaluate import evaluate, resolve_evaluate

    started = time.perf_counter()
    want = {
        "checkpoint_sha256": sha256_file(checkpoint),
        "dataset_digest": dataset_digest,
        "evaluate": ec,
    }
    marker = reusable(out / MARKER, want)
    if marker:
        result = _read_json(out / "eval.json") if marker.get("ok") else None
        if not marker.get("ok"):
            stages.add("evaluate", name, "reused", started, reason=marker.get("reason"))
            return None
        if result is not None:
            stages.add("evaluate", name, "reused", started, windows=result["windows"])
            return result
    (out / MARKER).unlink(missing_ok=True)
    try:
        cell = {"checkpoint": str(checkpoint), "dataset": str(dataset), "out": str(out)}
        settings = resolve_evaluate(ec.model_copy(update={**cell, "split": "all"}), out)
        result = evaluate(checkpoint, settings, log=lambda s: log(f"[evaluate {name}] {s}"))
    except ValueError as err:  # a test set without windows: an empty cell, said why
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / MARKER, {**want, "ok": False, "reason": str(err)})
        stages.add("evaluate", name, "empty", started, reason=str(err))
        return None
    write_json(out / MARKER, {**want, "ok": True})
    stages.add("evaluate", name, "ran", started, windows=result["windows"])
    return result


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


# ----------------------------------------------------------------------------- agreement
def stored_agreement(
    cfg: GenerationConfig, test_dirs: dict[str, Path], indices: Sequence[int], out_dir: Path
) -> dict[str, Any]:
    """`crossval.agreement`'s report for episodes `indices`, from the stored test labels;
    writes agreement.json and agreement.md into `out_dir`."""
    from crossval.agreement import _mean_residual, compare_pairs, markdown

    wanted = set(indices)
    backends = list(test_dirs)
    steps: dict[str, dict[int, dict[str, np.ndarray]]] = {}
    per_backend: dict[str, Any] = {}
    kinds: dict[int, Any] = {}
    for name, root in test_dirs.items():
        ds = Dataset(root)
        steps[name] = {
            int(e.metadata["index"]): e.steps
            for e in ds.episodes(AGREEMENT_FIELDS)
            if e.metadata["index"] in wanted
        }
        status = {}
        for m in ds.metadata():
            if m["index"] in wanted:
                kinds[m["index"]] = SimpleNamespace(primitive=m["primitive"], shape=m["shape"])
                status[str(m["index"])] = {
                    "status": m["status"],
                    "reason": m.get("reason", ""),
                    "steps": m.get("num_steps", 0),
                    "wall_s": None,
                }
        kept = [s for s in status.values() if s["status"] == "ok"]
        per_backend[name] = {
            "versions": ds.info.get("backend_versions", {}),
            "settings": backend_settings(ds.info, ds.info.get("backend", name)),
            "episodes_ok": len(kept),
            "episodes_rejected": len(status) - len(kept),
            "steps_kept": sum(s["steps"] for s in kept),
            "wall_s": float("nan"),
            "balance_residual_mean_abs": _mean_residual(steps[name]),
            "episodes": status,
        }
    pairs = compare_pairs(backends, steps, kinds)
    report = {
        "episodes": len(kinds),
        "backends": backends,
        "seed": cfg.seed,
        "indices": sorted(kinds),
        "source": "stored labels of the cross-validation test datasets (not re-simulated); "
        "wall s not measured",
        "kinds": {str(i): f"{s.primitive}/{s.shape}" for i, s in sorted(kinds.items())},
        "per_backend": per_backend,
        "pairs": pairs,
        "platform": {"python": platform.python_version(), "numpy": np.__version__},
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / "agreement.json", report)
    md = markdown(report).replace(
        "\n\n",
        f"\n\nTest episodes {sorted(kinds)}, from the stored test labels (the ones the "
        "models are scored on), not re-simulated; wall s: not measured.\n\n",
        1,
    )
    write_text(out_dir / "agreement.md", md)
    return report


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
