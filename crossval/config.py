"""Configuration of `drc crossval` (`[crossval]`); no torch or simulator import.

The run reuses the other sections of the same TOML file: the generation sections decide
every backend's episodes (only `sim.backend`, `generate.episodes` and `generate.out` are set
per backend), `[train]` the models (its `val_fraction`, `test_fraction` and `split_seed`
also define the cross-validation split by episode index) and `[evaluate]` the metrics.
`crossval.generate`, `crossval.train` and `crossval.evaluate` override fields of those
sections for this run only (e.g. `[crossval.train] epochs = 5`).
"""

from __future__ import annotations

import difflib
from typing import Any

from pydantic import Field, model_validator

from learning.config import EvaluateConfig, TrainConfig
from sims.config import KNOWN_BACKENDS, GenerateConfig, GenerationConfig, Section

SET_BY_CROSSVAL = {
    "generate": ("episodes", "out"),
    "train": ("dataset", "out"),
    "evaluate": ("checkpoint", "dataset", "out", "split"),
}
"""Fields crossval sets itself for every stage; overriding them is refused."""


def _check_keys(section: str, overrides: dict[str, Any], model: type[Section]) -> None:
    known = list(model.model_fields)
    for key in overrides:
        if key in SET_BY_CROSSVAL[section]:
            raise ValueError(f"crossval.{section}.{key} is set by crossval itself")
        if key not in known:
            hint = difflib.get_close_matches(key, known, n=1)
            extra = f" (did you mean `crossval.{section}.{hint[0]}`?)" if hint else ""
            raise ValueError(f"unknown field `crossval.{section}.{key}`{extra}")


class CrossvalConfig(Section):
    """`drc crossval`: train on each backend (and their mix), test on each backend."""

    backends: tuple[str, ...] = Field(
        ("mujoco", "drake"), description="simulators, each one dataset and one model"
    )
    episodes: int = Field(300, ge=3, le=10_000_000, description="episodes per backend")
    out: str = Field("runs/crossval", description="output directory of the whole run")
    mix: bool = Field(
        True,
        description="also train one model on the union of the backends (same epochs, so about "
        "len(backends)× the optimizer steps of a single-backend model)",
    )
    common_test: bool = Field(
        True,
        description="test every model on the test episodes every backend kept (not rejected), "
        "so each test column holds the same episode indices",
    )
    train_jobs: int = Field(
        1,
        ge=1,
        le=64,
        description="models trained at once, each in its own process (they share the CPU "
        "cores or the GPU); 1 = one after the other in this process",
    )
    agreement_episodes: int = Field(
        20, ge=0, description="first N test episodes compared across backends; 0 = none"
    )
    generate: dict[str, Any] = Field(
        default_factory=dict, description="[generate] fields overridden for this run"
    )
    train: dict[str, Any] = Field(
        default_factory=dict, description="[train] fields overridden for this run (e.g. epochs)"
    )
    evaluate: dict[str, Any] = Field(
        default_factory=dict, description="[evaluate] fields overridden for this run"
    )

    @model_validator(mode="after")
    def _valid(self) -> CrossvalConfig:
        if not self.backends:
            raise ValueError("crossval.backends must name at least one backend")
        if len(set(self.backends)) != len(self.backends):
            raise ValueError(f"crossval.backends has repeats: {list(self.backends)}")
        unknown = [b for b in self.backends if b not in KNOWN_BACKENDS]
        if unknown:
            raise ValueError(
                f"crossval.backends: {unknown} not known; known: {', '.join(KNOWN_BACKENDS)}"
            )
        _check_keys("generate", self.generate, GenerateConfig)
        _check_keys("train", self.train, TrainConfig)
        _check_keys("evaluate", self.evaluate, EvaluateConfig)
        return self

    @property
    def models(self) -> tuple[str, ...]:
        """Names of the trained models: one per backend, then "mix" (two or more backends)."""
        return self.backends + (("mix",) if self.mix and len(self.backends) > 1 else ())


class CrossvalRunConfig(GenerationConfig):
    """Every section `drc crossval` reads: generation, `[train]`, `[evaluate]`, `[crossval]`
    (`drc.config.Config` adds the sections of the other commands)."""

    train: TrainConfig = TrainConfig()
    evaluate: EvaluateConfig = EvaluateConfig()
    crossval: CrossvalConfig = CrossvalConfig()
