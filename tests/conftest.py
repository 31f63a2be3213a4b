"""Shared fixtures: tiny generation configs, one cached backend per config, a tiny model,
synthetic datasets, tiny training runs."""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from learning.config import TrainConfig
from sims.config import GenerationConfig, load_generation_config

TINY = {
    "tool.cells": 2,  # 27 nodes / 48 tetrahedra: the coarsest tool that still bends
    "policy.max_steps": 4,
    "policy.settle_time": 0.1,
    "camera.points": 32,
    "camera.width": 48,
    "camera.height": 36,
}
"""Overrides that make an episode cheap on every backend (fields: see sims/config.py)."""


def variant(name: str) -> dict[str, Any]:
    """Config overrides of a backend variant name: "mujoco", or "mujoco:trilinear" (a backend
    and its `sim.mujoco.tool_dof`)."""
    backend, _, dof = name.partition(":")
    return {"sim.backend": backend, **({"sim.mujoco.tool_dof": dof} if dof else {})}


@pytest.fixture(scope="session")
def tiny_config() -> Callable[..., GenerationConfig]:
    """`tiny_config(backend="mujoco", overrides=None)` → a small GenerationConfig;
    `overrides` are dotted fields ({"policy.max_steps": 8}) applied over TINY."""

    def make(backend: str = "mujoco", overrides: dict[str, Any] | None = None) -> GenerationConfig:
        return load_generation_config(None, {**TINY, **variant(backend), **(overrides or {})})

    return make


@pytest.fixture(scope="session")
def backend_for() -> Iterator[Callable[[GenerationConfig], Any]]:
    """`backend_for(cfg)` → a backend built once per distinct config (some backends compile
    kernels or meshes when built); all are closed at the end of the session."""
    from sims.backends.base import make_backend

    cache: dict[str, Any] = {}

    def get(cfg: GenerationConfig):
        key = cfg.model_dump_json()
        if key not in cache:
            cache[key] = make_backend(cfg)
        return cache[key]

    yield get
    for backend in cache.values():
        backend.close()


# -- CI runs every backend -----------------------------------------------------------------
_SKIPPED: list[str] = []


def pytest_runtest_logreport(report) -> None:
    if report.skipped:
        _SKIPPED.append(f"{report.nodeid}: {report.longrepr}")


def pytest_collectreport(report) -> None:
    if report.skipped:
        _SKIPPED.append(f"{report.nodeid}: {report.longrepr}")


def pytest_sessionfinish(session, exitstatus) -> None:
    """Under CI (CI=true) every simulator and torch are installed, so a skipped test means a
    missing install step: fail the run instead of passing silently."""
    if os.environ.get("CI", "").lower() in ("1", "true", "yes") and _SKIPPED:
        print("\nCI installs every backend, but these tests were skipped:", file=sys.stderr)
        for line in _SKIPPED:
            print(f"  {line}", file=sys.stderr)
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


TINY_MODEL = {
    "latent_size": 16,
    "point_widths": (16, 32),
    "vertex_widths": (16,),
    "hidden": 32,
    "head_hidden": 32,
    "threads": 1,
    "device": "cpu",
}
"""TrainConfig fields of a model that trains in a second or so on one CPU thread."""


@dataclass(frozen=True)
class TinyModel:
    """TINY_MODEL (with `fields` over it) as a TrainConfig, as `--set` arguments, or as the
    lines of a TOML `[train]` table."""

    fields: dict[str, Any] = field(default_factory=lambda: dict(TINY_MODEL))

    def config(self, dataset: Any = "", out: Any = "", **fields: Any) -> TrainConfig:
        return TrainConfig(dataset=str(dataset), out=str(out), **{**self.fields, **fields})

    def with_(self, **fields: Any) -> TinyModel:
        return TinyModel({**self.fields, **fields})

    def _values(self) -> dict[str, str]:
        """Each field as a TOML value (JSON reads the same for numbers, strings, arrays)."""
        return {
            k: json.dumps(list(v) if isinstance(v, tuple) else v) for k, v in self.fields.items()
        }

    def set_args(self) -> list[str]:
        return [a for k, v in self._values().items() for a in ("--set", f"train.{k}={v}")]

    def toml(self) -> str:
        return "\n".join(f"{k} = {v}" for k, v in self._values().items())


@pytest.fixture(scope="session")
def tiny_model() -> TinyModel:
    """The tiny model of TINY_MODEL: `.config(dataset, out, **fields)` → TrainConfig,
    `.set_args()` → `drc train` arguments, `.toml()` → `[train]` lines, `.with_(**fields)`."""
    return TinyModel()


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory) -> Callable[..., Path]:
    """`synthetic_dataset(episodes, num_steps, cloud_points, seed)` → a synthetic dataset
    (`learning.synthetic`, written through the real store), made once per distinct arguments
    and shared by the session: copy it before changing it."""
    made: dict[tuple[int, ...], Path] = {}

    def make(episodes: int = 10, num_steps: int = 10, cloud_points: int = 32, seed: int = 3):
        from learning.synthetic import write_synthetic_dataset

        key = (episodes, num_steps, cloud_points, seed)
        if key not in made:
            root = tmp_path_factory.mktemp("synthetic") / "data"
            made[key] = write_synthetic_dataset(
                root, episodes=episodes, num_steps=num_steps, cloud_points=cloud_points, seed=seed
            )
        return made[key]

    return make


@pytest.fixture(scope="session")
def synthetic(synthetic_dataset) -> Path:
    """A synthetic dataset of 10 episodes × 8 steps (16 cloud points, seed 3), the one
    `trained_run` trained on; copy it before changing it."""
    return synthetic_dataset(episodes=10, num_steps=8, cloud_points=16, seed=3)


TRAIN_RUN = {"horizon": 2, "batch_size": 16, "log_every": 1000}
"""Training fields of the one-epoch runs of `train_cmd`, besides the tiny model."""


@pytest.fixture(scope="session")
def train_cmd(tiny_model) -> Callable[..., list[str]]:
    """`train_cmd(dataset, out, *extra)` → `drc train` arguments of a one-epoch tiny run."""
    sets = tiny_model.with_(**TRAIN_RUN).set_args()

    def make(dataset: str | Path, out: str | Path, *extra: str) -> list[str]:
        return ["train", "--dataset", str(dataset), "--out", str(out), "--epochs", "1",
                *extra, *sets]  # fmt: skip

    return make


@pytest.fixture(scope="session")
def trained_run(synthetic, tmp_path_factory, train_cmd) -> Path:
    """The run directory of `train_cmd(synthetic, ...)` through `drc train` (best.pt,
    last.pt, history.json); copy it before changing it."""
    pytest.importorskip("torch")
    from drc.cli import main

    out = tmp_path_factory.mktemp("run") / "train"
    assert main(train_cmd(synthetic, out)) == 0
    return out


@pytest.fixture(scope="session")
def quick_dataset(synthetic_dataset) -> Path:
    """A synthetic dataset of 4 episodes × 8 steps (16 cloud points, seed 5), the one
    `quick_checkpoint` trained on."""
    return synthetic_dataset(episodes=4, num_steps=8, cloud_points=16, seed=5)


@pytest.fixture(scope="session")
def quick_checkpoint(quick_dataset, tiny_model, tmp_path_factory) -> Path:
    """best.pt of a narrower tiny model trained two epochs on `quick_dataset` by
    `learning.train` (a few optimizer steps): for tests that need a checkpoint, not its
    accuracy."""
    pytest.importorskip("torch")
    from learning.train import train

    model = tiny_model.with_(
        latent_size=8,
        point_widths=(8, 16),
        vertex_widths=(8,),
        hidden=16,
        head_hidden=16,
        warmup_steps=1,
        log_every=1000,
        epochs=2,
        batch_size=8,
        val_fraction=0.25,
        test_fraction=0.0,
        horizon=2,
    )
    out = tmp_path_factory.mktemp("train")
    return train(model.config(quick_dataset, out), log=lambda s: None)
