"""The stages of `drc crossval` (`crossval.matrix`), each resumable and reused when its
inputs did not change: where each writes (`Layout`), the record of what ran (`Stages`), the
reuse test (`reusable`), and the generate, derive, train and evaluate steps of one column or
model. `crossval.matrix` plans a run and drives these in order."""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from crossval.config import CrossvalRunConfig, Variant
from learning.config import EvaluateConfig, TrainConfig
from sims.config import ConfigError, GenerationConfig, parse_config
from sims.jsonio import write_json
from sims.store import (
    Dataset,
    assemble_manifest,
    content_digest,
    digest_matches,
    sha256_file,
    shard_name,
    write_shard,
)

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
    if variant is not None:
        cfg = variant.apply(cfg)
    data = cfg.model_dump(mode="json", include=set(GenerationConfig.model_fields))
    data["sim"]["backend"] = backend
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
