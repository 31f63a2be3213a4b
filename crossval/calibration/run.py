"""`drc calibrate`'s whole run: plan (every refusal before any work), the reference's labels
of the three sets, the searches on the fit set, the choice on the choose set, the agreement of
the start, the result and the compared settings on every set, the press test, the files."""

from __future__ import annotations

import platform
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from crossval.calibration.cache import LabelCache
from crossval.calibration.config import CalibrateConfig, CalibrationProvenance
from crossval.calibration.config_file import calibrated_toml
from crossval.calibration.episodes import (
    EpisodeRunner,
    batched,
    check_every_kind,
    kinds,
    with_seed,
)
from crossval.calibration.loss import LOSS_TERMS, Steps, agreement, loss
from crossval.calibration.report import header, loss_curve, markdown, press_curve
from crossval.calibration.search import Budget, Entry, best_of_generations, search, starts
from sims.config import GenerationConfig
from sims.fittable import Parameter, check_bounds, fitted_config, resolve_params, with_values
from sims.jsonio import write_json, write_text

PRESS_DEPTHS = (0.001, 0.003, 0.005)
"""m past first touch: the press test's depths (`sims.press`, bench/press.py)."""
START = "start"
"""The candidate (and agreement row) of the config's own values."""

Runs = dict[int, Steps | None]


@dataclass
class Plan:
    """What a run does, resolved and checked from the config before any episode runs."""

    calib: CalibrateConfig
    cfg: GenerationConfig
    """The fitted backend at the start values (the run's seed)."""
    ref_cfg: GenerationConfig
    params: dict[str, Parameter]
    sets: dict[str, tuple[int, list[int]]]
    caches: dict[str, LabelCache]
    compare: dict[str, GenerationConfig]
    out_dir: Path
    config_out: Path
    cma_seed: int
    runner: EpisodeRunner

    def on(self, cfg: GenerationConfig, name: str) -> GenerationConfig:
        """`cfg` on set `name`: its seed, a batch as large as the set (Warp)."""
        seed, indices = self.sets[name]
        return batched(with_seed(cfg, seed), len(indices))


def make_plan(cfg: GenerationConfig, calib: CalibrateConfig) -> Plan:
    """The run of `calib` from `cfg`'s generation sections; ConfigError for a backend that
    cannot be fitted, unknown parameters, bounds outside an option's range, sets that share
    episodes or seeds, or a fit set that misses a (primitive, shape)."""
    cand = with_values(cfg, {"sim.backend": calib.backend})
    if calib.start is not None:
        cand = calib.start.apply(cand)
    params = resolve_params(calib.backend, calib.params, cand)
    check_bounds(cand, params)
    sets = calib.sets(cfg.seed)
    check_every_kind(cand, sets["fit"][1], "calibrate.fit")
    ref = with_values(cfg, {"sim.backend": calib.reference})
    return Plan(
        calib=calib,
        cfg=cand,
        ref_cfg=ref,
        params=params,
        sets=sets,
        caches={n: LabelCache(calib.cache, with_seed(ref, s)) for n, (s, _) in sets.items()},
        compare={n: v.apply(cand) for n, v in calib.compare.items()},
        out_dir=calib.out_dir(),
        config_out=calib.config_path(),
        cma_seed=cfg.seed if calib.cma_seed is None else calib.cma_seed,
        runner=EpisodeRunner(calib.workers),
    )


def _searches(plan: Plan, refs: dict[str, Runs], progress: bool) -> list[list[Entry]]:
    from sims.store import config_digest

    seed, fit = plan.sets["fit"]
    fit_cfg = with_seed(plan.cfg, seed)
    identity = {
        "params": list(plan.params),
        "seed": seed,
        "episodes": fit,
        "reference_digest": plan.caches["fit"].digest,
        "start_digest": config_digest(fit_cfg.model_dump(mode="json")),
    }
    c = plan.calib
    budget = Budget(
        c.max_evaluations, None if c.max_minutes is None else 60 * c.max_minutes, c.sigma0
    )
    return [
        search(fit_cfg, plan.params, fit, refs["fit"], identity, s, budget, plan.runner, progress)
        for s in starts(plan.params, plan.cfg, c.starts, plan.cma_seed, plan.out_dir)
    ]


def _candidates(plan: Plan, logs: list[list[Entry]]) -> list[dict[str, Any]]:
    """The config's own values, then the best of each start's generations (distinct)."""
    out = [{"label": START, "start": 0, "generation": -1, "entry": logs[0][0]}]
    for k, log in enumerate(logs):
        for e in best_of_generations(log, plan.calib.candidates):
            if k == 0 and e["generation"] == -1:
                continue
            out.append(
                {
                    "label": f"start {k}, generation {e['generation']}",
                    "start": k,
                    "generation": e["generation"],
                    "entry": e,
                }
            )
    for c in out:
        c.update(values=c["entry"]["values"], fit_loss=c["entry"]["loss"])
    return out


def _choose(
    plan: Plan, candidates: list[dict[str, Any]], refs: dict[str, Runs], say: Callable
) -> tuple[dict[str, Any], dict[str, Runs]]:
    """The candidate of least loss on the choose set (on the fit set without one), and every
    candidate's choose-set episodes by label; each candidate gets its `choose_loss`."""
    if "choose" not in plan.sets:
        return min(candidates, key=lambda c: c["fit_loss"]), {}
    _, indices = plan.sets["choose"]
    runs: dict[str, Runs] = {}
    for c in candidates:
        cfg, _ = fitted_config(plan.on(plan.cfg, "choose"), plan.params, c["entry"]["unit"])
        runs[c["label"]] = plan.runner(cfg, indices)
        c["choose_loss"], c["choose_terms"] = loss(refs["choose"], runs[c["label"]])
        say(f"{c['label']}: fit loss {c['fit_loss']:.3f}, choose loss {c['choose_loss']:.3f}")
    return min(candidates, key=lambda c: c["choose_loss"]), runs


def _agreements(
    plan: Plan, configs: dict[str, GenerationConfig], refs: dict[str, Runs], known: dict
) -> dict[str, dict[str, Any]]:
    """Set → config name → `agreement` with the reference (runs in `known`, keyed by (set,
    name), are not run again; those of the compared settings come through the label cache)."""
    out: dict[str, dict[str, Any]] = {}
    for name, (_, indices) in plan.sets.items():
        k = kinds(plan.cfg, indices)
        out[name] = {}
        for label, cfg in configs.items():
            runs = known.get((name, label))
            if runs is None and label in plan.compare:
                cache = LabelCache(plan.calib.cache, plan.on(cfg, name))
                runs = cache.get(indices, None, plan.runner)
            elif runs is None:
                runs = plan.runner(plan.on(cfg, name), indices)
            out[name][label] = agreement(refs[name], runs, k)
    return out


def press_forces(cfg: GenerationConfig) -> list[float]:
    """The press test's force (N) at PRESS_DEPTHS on `cfg`'s backend."""
    from sims.backends.base import make_backend
    from sims.press import run_press

    backend = make_backend(cfg)
    try:
        return [run_press(backend, cfg, d).force for d in PRESS_DEPTHS]
    finally:
        backend.close()


def git_commit() -> str:
    """The commit of this checkout ("unknown" outside git)."""
    try:
        return subprocess.run(
            ["git", "-C", str(Path(__file__).resolve().parent), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _describe(plan: Plan, logs: list[list[Entry]], values: dict[str, float]) -> dict[str, Any]:
    """The report's account of the sets, the parameters and the searches."""
    from sims.backends.base import backend_class

    back, ref = plan.calib.backend, plan.calib.reference
    sets = {}
    for name, (seed, indices) in plan.sets.items():
        counts: dict[str, int] = {}
        for kind in kinds(plan.cfg, indices).values():
            counts[kind] = counts.get(kind, 0) + 1
        sets[name] = {
            "seed": seed,
            "episodes": indices,
            "kinds": counts,
            "reference_digest": plan.caches[name].digest,
        }
    params = {
        n: {
            "option": p.option,
            "bounds": [p.low, p.high],
            "scale": "log" if p.log else "linear",
            "default": p.current(plan.cfg),
            "fitted": values[n],
            "meaning": p.meaning,
        }
        for n, p in plan.params.items()
    }
    searches = [
        {
            "start": k,
            "x0": log[0]["x0"],
            "cma_seed": log[0]["cma_seed"],
            "evaluations": len(log),
            "loss_start": log[0]["loss"],
            "loss_best": min(e["loss"] for e in log),
            "terms_start": log[0]["terms"],
            "terms_best": min(log, key=lambda e: e["loss"])["terms"],
        }
        for k, log in enumerate(logs)
    ]
    return {
        "backend": back,
        "reference": ref,
        "versions": {b: backend_class(b).versions() for b in (back, ref)},
        "seed": plan.cfg.seed,
        "cma_seed": plan.cma_seed,
        "sets": sets,
        "params": params,
        "loss_terms": {k: {"weight": w, "scale": s} for k, (w, s) in LOSS_TERMS.items()},
        "search": {"evaluations": sum(len(log) for log in logs), "starts": searches},
    }


def run_calibration(
    cfg: GenerationConfig, calib: CalibrateConfig, command: str = "", progress: bool = False
) -> dict[str, Any]:
    """Fit `calib.backend` to `calib.reference` (the protocol of crossval.calibration.config),
    write `out`/{calibration.json, calibration.md, loss.png, press.png, config.json} and the
    calibrated config at `config_out`; return the report (calibration.json's content)."""
    plan = make_plan(cfg, calib)
    try:
        if calib.search_only:
            refs = {"fit": plan.caches["fit"].get(plan.sets["fit"][1], None, plan.runner)}
            logs = _searches(plan, refs, progress)
            return {"search": {"evaluations": sum(len(log) for log in logs)}}
        report, fitted, logs = _run(plan, progress)
    finally:
        plan.runner.close()
    report.update(command=command, commit=git_commit(), calibrate=calib.model_dump(mode="json"))
    report["platform"] = {"python": platform.python_version(), "numpy": np.__version__}
    _write(plan, report, fitted, logs)
    return report


def _run(plan: Plan, progress: bool) -> tuple[dict[str, Any], GenerationConfig, list]:
    """The run's work: references, searches, choice, agreement, press (in that order)."""
    say = (lambda m: print(f"[calibrate] {m}", flush=True)) if progress else (lambda m: None)
    calib, seconds = plan.calib, {}
    t0 = time.perf_counter()
    refs = {n: plan.caches[n].get(idx, say, plan.runner) for n, (_, idx) in plan.sets.items()}
    seconds["reference"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    logs = _searches(plan, refs, progress)
    seconds["search"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    candidates = _candidates(plan, logs)
    chosen, choose_runs = _choose(plan, candidates, refs, say)
    seconds["choose"] = time.perf_counter() - t0
    fitted, values = fitted_config(plan.cfg, plan.params, chosen["entry"]["unit"])
    known = {("choose", START): choose_runs.get(START)}
    known[("choose", "fitted")] = choose_runs.get(chosen["label"])
    t0 = time.perf_counter()
    agree = _agreements(plan, {START: plan.cfg, "fitted": fitted, **plan.compare}, refs, known)
    seconds["agreement"] = time.perf_counter() - t0
    report = _describe(plan, logs, values)
    report["candidates"] = [{k: v for k, v in c.items() if k != "entry"} for c in candidates]
    report.update(chosen=chosen["label"], agreement=agree, seconds=seconds)
    if calib.press:
        t0 = time.perf_counter()
        report["press"] = {
            "depths_m": list(PRESS_DEPTHS),
            calib.reference: press_forces(plan.ref_cfg),
            START: press_forces(plan.cfg),
            "fitted": press_forces(fitted),
        }
        seconds["press"] = time.perf_counter() - t0
    return report, fitted, logs


def _write(plan: Plan, report: dict[str, Any], fitted: GenerationConfig, logs: list) -> None:
    out = plan.out_dir
    out.mkdir(parents=True, exist_ok=True)
    loss_curve(logs, out / "loss.png", f"{report['backend']} fitted to {report['reference']}")
    if "press" in report:
        press_curve(report, out / "press.png")
    data_out = plan.calib.data_out()
    recorded = fitted.model_copy(
        update={"generate": fitted.generate.model_copy(update={"out": data_out})}
    )
    write_json(out / "config.json", recorded.model_dump(mode="json"))  # = the TOML written
    write_json(out / "calibration.json", report)
    write_text(out / "calibration.md", markdown(report))
    provenance = CalibrationProvenance.from_report(report)
    toml = calibrated_toml(fitted, header(report), provenance, data_out)
    write_text(plan.config_out, toml)
