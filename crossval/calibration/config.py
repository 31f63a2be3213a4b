"""Configuration of `drc calibrate` (`[calibrate]`) and the provenance a calibrated config
carries (`[calibration]`); no simulator import.

The protocol: three disjoint sets of scripted episodes. The **fit** set scores the search's
candidates; the **choose** set picks among the best candidates of every start (and, across
runs, between time steps); the **report** set, of another seed, is seen by neither and is
where the result is reported. Episode i of seed s is `sims.scene.sample_episode` of (s, i),
the same on every backend; consecutive indices cycle through every (primitive, shape).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import Field, model_validator

from crossval.config import Variant
from sims.config import KNOWN_BACKENDS, ConfigError, Section


class EpisodeSet(Section):
    """Episodes `first_episode` … `first_episode + episodes − 1` of seed `seed` (None: the
    run's `seed`)."""

    episodes: int = Field(ge=0, le=100_000, description="how many (0: none)")
    first_episode: int = Field(ge=0, le=10_000_000, description="index of the first")
    seed: int | None = Field(None, ge=0, le=2**63 - 1, description="None: the run's seed")

    def indices(self) -> list[int]:
        """The episode indices of the set."""
        return list(range(self.first_episode, self.first_episode + self.episodes))

    def seed_of(self, run_seed: int) -> int:
        """The seed its episodes are sampled with."""
        return run_seed if self.seed is None else self.seed


class FitSet(EpisodeSet):
    """`[calibrate.fit]`: scores the search's candidates; must hold every (primitive, shape)
    of the scene. 30 episodes: 5 of each of the 6 kinds."""

    episodes: int = Field(30, ge=1, le=100_000)
    first_episode: int = Field(1000, ge=0, le=10_000_000)


class ChooseSet(EpisodeSet):
    """`[calibrate.choose]`: picks the result among the best candidates of every start (4 of
    each kind)."""

    episodes: int = Field(24, ge=0, le=100_000)
    first_episode: int = Field(2000, ge=0, le=10_000_000)


class ReportSet(EpisodeSet):
    """`[calibrate.report]`: episodes of a seed neither fit nor choose uses, where the result
    is reported (5 of each kind)."""

    episodes: int = Field(30, ge=0, le=100_000)
    first_episode: int = Field(0, ge=0, le=10_000_000)
    seed: int | None = Field(1, ge=0, le=2**63 - 1)


SET_NAMES = ("fit", "choose", "report")
"""The three sets of the protocol, in the order they are used."""


class CalibrateConfig(Section):
    """`drc calibrate`: fit `backend`'s own options to `reference`'s labels."""

    backend: str = Field("mujoco", description="the backend fitted (sims.fittable.FITTABLE)")
    reference: str = Field("drake", description="the backend whose labels are the target")
    params: tuple[str, ...] | None = Field(
        None,
        description="names of sims.fittable.FITTABLE[backend] to fit; None: DEFAULT_FIT[backend]",
    )
    start: Variant | None = Field(
        None,
        description="the setting the search starts from (`[calibrate.start]`, as a compared "
        "setting: `options_from` a TOML file, `options` over it; its backend is `backend`); "
        "None: the run's own [sim.<backend>]",
    )
    fit: FitSet = FitSet()
    choose: ChooseSet = ChooseSet()
    report: ReportSet = ReportSet()
    starts: int = Field(
        1,
        ge=1,
        le=32,
        description="CMA-ES searches: the first from the config's values, each other from a "
        "point drawn uniformly in the bounds",
    )
    candidates: int = Field(
        4, ge=1, le=64, description="best distinct points of each start run on the choose set"
    )
    max_evaluations: int = Field(
        200, ge=1, le=100_000, description="loss evaluations per start (its start point included)"
    )
    max_minutes: float | None = Field(
        None, gt=0.0, description="stop each start's search after this long (wall)"
    )
    cma_seed: int | None = Field(
        None, ge=0, le=2**31 - 2, description="CMA-ES seed (None: the run's seed)"
    )
    sigma0: float = Field(0.25, gt=0.0, le=1.0, description="CMA-ES step, of each unit range")
    press: bool = Field(True, description="run the press test at the start and the result")
    search_only: bool = Field(
        False,
        description="stop after the searches (their logs in `out`): e.g. the searches on a "
        "many-core machine without the reference simulator, given its cached labels; the same "
        "run without it resumes them and finishes",
    )
    workers: int = Field(
        1,
        ge=1,
        le=256,
        description="processes the episodes of each evaluation are split over (each runs its "
        "share as one process would: the same labels); 1 runs them in this process",
    )
    compare: dict[str, Variant] = Field(
        default_factory=dict,
        description="named simulator settings (`[calibrate.compare.<name>]`, as crossval's "
        "variants) reported beside the start and the result on every set, e.g. the defaults or "
        "an earlier calibrated config",
    )
    out: str | None = Field(
        None, description="report and search state (None: runs/calibration/<backend>)"
    )
    config_out: str | None = Field(
        None, description="the calibrated config (None: configs/calibrated/<backend>.toml)"
    )
    cache: str = Field(
        "runs/calibration/reference",
        description="labels cache of the reference and the compared settings: "
        "<cache>/<config digest>/<episode>.npz",
    )

    @model_validator(mode="after")
    def _valid(self) -> CalibrateConfig:
        for field, name in (("backend", self.backend), ("reference", self.reference)):
            if name not in KNOWN_BACKENDS:
                raise ValueError(
                    f"calibrate.{field} {name!r} is not known; known: {', '.join(KNOWN_BACKENDS)}"
                )
        if self.backend == self.reference:
            raise ValueError(
                f"calibrate.backend and calibrate.reference are both {self.backend!r}: name two "
                "backends"
            )
        if self.start is not None and self.start.backend != self.backend:
            raise ValueError(
                f"calibrate.start.backend {self.start.backend!r} is not calibrate.backend "
                f"{self.backend!r}: the search starts from a setting of the backend it fits"
            )
        for name, v in self.compare.items():
            if v.backend == self.reference:
                raise ValueError(
                    f"calibrate.compare.{name}: backend {v.backend!r} is the reference"
                )
        return self

    def out_dir(self) -> Path:
        """Where the report and the search state go (`out`, else runs/calibration/<backend>)."""
        return Path(self.out or f"runs/calibration/{self.backend}")

    def config_path(self) -> Path:
        """Where the calibrated config goes (`config_out`, else configs/calibrated/<backend>)."""
        return Path(self.config_out or f"configs/calibrated/{self.backend}.toml")

    def data_out(self) -> str:
        """`generate.out` of the calibrated config: runs/calibrated-<run>/data, <run> the
        name of `out_dir()` (e.g. mujoco-2ms), the backend's name and a dash before it
        where it does not start with that name (runs/calibration/mujoco: calibrated-mujoco,
        the name of configs/calibrated/mujoco.toml's data)."""
        name = self.out_dir().name
        if not name.startswith(self.backend):
            name = f"{self.backend}-{name}" if name else self.backend
        return f"runs/calibrated-{name}/data"

    def sets(self, run_seed: int) -> dict[str, tuple[int, list[int]]]:
        """Set name → (seed, episode indices), the empty sets left out. ConfigError when two
        sets share an episode or the report set's seed is one fit or choose uses."""
        sets = {
            n: (s.seed_of(run_seed), s.indices())
            for n in SET_NAMES
            if (s := getattr(self, n)).episodes > 0
        }
        names = list(sets)
        for k, a in enumerate(names):
            for b in names[k + 1 :]:
                (sa, ia), (sb, ib) = sets[a], sets[b]
                shared = sorted(set(ia) & set(ib)) if sa == sb else []
                if shared:
                    raise ConfigError(
                        f"calibrate.{a} and calibrate.{b} share episodes {shared[0]}..{shared[-1]} "
                        f"of seed {sa}: move calibrate.{b}.first_episode past {ia[-1]} or give "
                        "it another seed"
                    )
        if "report" in sets:
            seen = {sets[n][0] for n in ("fit", "choose") if n in sets}
            if sets["report"][0] in seen:
                raise ConfigError(
                    f"calibrate.report.seed {sets['report'][0]} is a seed fit or choose uses; "
                    "the report set must come from a seed neither saw (set calibrate.report.seed)"
                )
        return sets


class SetProvenance(Section):
    """One episode set of a calibration and the agreement there (means of `metrics`)."""

    seed: int
    episodes: list[int]
    reference_digest: str
    start: list[float] = Field(default_factory=list, description="the start config's")
    fitted: list[float] = Field(default_factory=list, description="the calibrated config's")


class CalibrationProvenance(Section):
    """`[calibration]` of a calibrated config (`drc calibrate`): how it was fitted. Read and
    checked by `drc.config`, used by no run."""

    reference: str
    reference_versions: list[str]
    backend_versions: list[str]
    fitted: list[str] = Field(description="names of the fitted parameters")
    starts: int = 1
    cma_seed: int
    evaluations: int = Field(description="loss evaluations of every start")
    chosen: str = Field(description="the candidate the choose set picked")
    metrics: list[str] = Field(description="what the sets' start and fitted lists hold")
    fit: SetProvenance
    choose: SetProvenance | None = None
    report: SetProvenance | None = None
    commit: str
    command: str = ""
    note: str | None = Field(None, description="anything the fields above do not say")

    @classmethod
    def from_report(cls, report: dict[str, Any]) -> CalibrationProvenance:
        """The provenance of a `drc calibrate` report (calibration.json's content)."""
        from crossval.agreement import PER_STEP

        ref, back = report["reference"], report["backend"]

        def one(name: str) -> SetProvenance | None:
            s = report["sets"].get(name)
            if s is None:
                return None
            agree = report["agreement"][name]
            return SetProvenance(
                seed=s["seed"],
                episodes=s["episodes"],
                reference_digest=s["reference_digest"],
                start=[round(agree["start"][k]["mean"], 6) for k in PER_STEP],
                fitted=[round(agree["fitted"][k]["mean"], 6) for k in PER_STEP],
            )

        return cls(
            reference=ref,
            reference_versions=[f"{k} {v}" for k, v in report["versions"][ref].items()],
            backend_versions=[f"{k} {v}" for k, v in report["versions"][back].items()],
            fitted=list(report["params"]),
            starts=len(report["search"]["starts"]),
            cma_seed=report["cma_seed"],
            evaluations=report["search"]["evaluations"],
            chosen=report["chosen"],
            metrics=list(PER_STEP),
            fit=one("fit"),
            choose=one("choose"),
            report=one("report"),
            commit=report["commit"],
            command=report["command"],
        )
