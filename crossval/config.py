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
import re
from typing import Any

from pydantic import Field, model_validator

from learning.config import EvaluateConfig, TrainConfig
from sims.config import (
    BACKENDS,
    KNOWN_BACKENDS,
    ConfigError,
    GenerateConfig,
    GenerationConfig,
    OutDir,
    Section,
    parse_config,
    read_toml,
)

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


VARIANT_NAME = r"^[a-z][a-z0-9_]{0,39}$"
"""A variant's name: also its dataset, model and column name (`OUT/data/<name>`)."""


class Variant(Section):
    """One named setting of a simulator in a cross-validation run, e.g. a calibrated and a
    default MuJoCo side by side. A variant changes the simulator's own options
    (`[sim.<backend>]`) and `sim.device`, nothing else: the scene, tool, policy and camera
    are the run's, so every variant simulates the same episodes.

    Its `[sim.<backend>]` section is: the defaults, then the `[sim.<backend>]` section of
    `options_from` (a TOML file, e.g. `configs/calibrated/mujoco.toml`), then `options`. The
    run file's own `[sim.<backend>]` is not used for it."""

    backend: str = Field(description="the simulator: one of sims.config.KNOWN_BACKENDS")
    options_from: str | None = Field(
        None, description="TOML file whose [sim.<backend>] section the variant takes"
    )
    options: dict[str, Any] = Field(
        default_factory=dict, description="[sim.<backend>] fields over those of options_from"
    )
    device: str | None = Field(
        None,
        pattern=r"^(cpu|cuda(:\d+)?)$",
        description="sim.device for this variant (default: the run's sim.device)",
    )

    @model_validator(mode="after")
    def _valid(self) -> Variant:
        if self.backend not in KNOWN_BACKENDS:
            raise ValueError(
                f"backend {self.backend!r} is not known; known: {', '.join(KNOWN_BACKENDS)}"
            )
        self.resolved_options()  # refuse unknown fields and out-of-range values now
        return self

    def resolved_options(self) -> dict[str, Any]:
        """The variant's `[sim.<backend>]` section, validated (JSON dict, defaults filled)."""
        model = BACKENDS[self.backend].options
        data: dict[str, Any] = {}
        if self.options_from is not None:
            sim = read_toml(self.options_from).get("sim", {})
            data.update(sim.get(self.backend, {}) if isinstance(sim, dict) else {})
        data.update(self.options)
        try:
            return parse_config(model, data).model_dump(mode="json")
        except ConfigError as err:
            raise ValueError(f"[sim.{self.backend}] of this variant: {err}") from None


class CrossvalConfig(Section):
    """`drc crossval`: train on each backend (and their mix), test on each backend."""

    backends: tuple[str, ...] = Field(
        ("mujoco", "drake"),
        description="simulators (backend names, with the run's [sim.<backend>]) or names of "
        "`crossval.variants`; each one dataset, one model and one test column",
    )
    variants: dict[str, Variant] = Field(
        default_factory=dict,
        description="named simulator settings (`[crossval.variants.<name>]`) that "
        "`crossval.backends` may list beside plain backend names",
    )
    episodes: int = Field(300, ge=3, le=10_000_000, description="episodes per backend")
    out: OutDir = Field("runs/crossval", description="output directory of the whole run")
    mix: bool = Field(
        True,
        description="also train one model on the union of the backends (same epochs, so about "
        "len(backends)× the optimizer steps of a single-backend model)",
    )
    mix_of: tuple[str, ...] | None = Field(
        None,
        description="the columns of `backends` whose training data the mix model joins (two or "
        "more); None joins them all",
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
        for name in self.variants:
            if name in KNOWN_BACKENDS or name == "mix" or not re.fullmatch(VARIANT_NAME, name):
                raise ValueError(
                    f"crossval.variants.{name}: a variant's name is lower-case letters, digits "
                    f"and '_' (≤ 40, a letter first), not a backend's name or 'mix'"
                )
        unknown = [b for b in self.backends if b not in KNOWN_BACKENDS and b not in self.variants]
        if unknown:
            raise ValueError(
                f"crossval.backends: {unknown} not known; known backends: "
                f"{', '.join(KNOWN_BACKENDS)}; variants: {', '.join(self.variants) or 'none'}"
            )
        if self.mix_of is not None:
            outside = [b for b in self.mix_of if b not in self.backends]
            if outside or len(set(self.mix_of)) < 2:
                raise ValueError(
                    f"crossval.mix_of: {list(self.mix_of)} must name two or more different "
                    f"columns of crossval.backends {list(self.backends)}"
                    + (f"; not columns: {outside}" if outside else "")
                )
        _check_keys("generate", self.generate, GenerateConfig)
        _check_keys("train", self.train, TrainConfig)
        _check_keys("evaluate", self.evaluate, EvaluateConfig)
        return self

    def simulator(self, name: str) -> str:
        """The backend (`sim.backend`) that column `name` of `backends` runs."""
        return self.variants[name].backend if name in self.variants else name

    @property
    def mix_columns(self) -> tuple[str, ...]:
        """The columns the mix model trains on (`mix_of`, else every backend)."""
        return self.backends if self.mix_of is None else tuple(self.mix_of)

    @property
    def models(self) -> tuple[str, ...]:
        """Names of the trained models: one per backend, then "mix" (two or more backends)."""
        return self.backends + (("mix",) if self.mix and len(self.mix_columns) > 1 else ())


class CrossvalRunConfig(GenerationConfig):
    """Every section `drc crossval` reads: generation, `[train]`, `[evaluate]`, `[crossval]`
    (`drc.config.Config` adds the sections of the other commands)."""

    train: TrainConfig = TrainConfig()
    evaluate: EvaluateConfig = EvaluateConfig()
    crossval: CrossvalConfig = CrossvalConfig()
