"""The search: CMA-ES (the `cma` package, gradient-free: Newton's VBD has no gradients) over
a backend's fitted parameters, each mapped to [0, 1] (log or linear between its bounds).

A candidate is scored by `crossval.calibration.loss.loss` on the fit set, all run as one batch
where the backend batches (Warp: one world each). A search is resumable: every evaluation is
appended to `evaluations.jsonl` and the optimizer's state pickled after each generation
(`cma.pkl`); a rerun of the same search continues from there, and a different search in the
same directory is refused (its identity is in every log line).
"""

from __future__ import annotations

import json
import os
import pickle
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from crossval.calibration.episodes import EpisodeRunner, batched
from crossval.calibration.loss import Steps, loss
from sims.config import ConfigError, GenerationConfig
from sims.fittable import Parameter, fitted_config

Entry = dict[str, Any]
"""One evaluation of the log: identity, generation, unit point, values, loss, terms, wall_s."""


@dataclass(frozen=True)
class Start:
    """One CMA-ES search: its number, where it starts (unit cube), its seed, its directory."""

    number: int
    x0: list[float]
    seed: int
    out_dir: Path


@dataclass(frozen=True)
class Budget:
    """When a search stops: `max_evaluations` (its start point's included; checked between
    generations, so the last one is completed), after `max_seconds` of wall time, or when
    CMA-ES converges. `sigma0` is its first step, of each unit range."""

    max_evaluations: int = 200
    max_seconds: float | None = None
    sigma0: float = 0.25


def read_log(path: Path) -> list[Entry]:
    """The evaluations of a search's `evaluations.jsonl` (none if it is not there)."""
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:  # a line cut short by an interruption
            break
    return out


def _check_same_search(log: list[Entry], identity: dict[str, Any], path: Path) -> None:
    for key, value in identity.items():
        if log and key in log[0] and log[0][key] != value:
            raise ConfigError(
                f"{path} holds a search with {key} {log[0][key]}, not {value}: use another "
                "calibrate.out or remove it"
            )


def _optimizer(start: Start, state_path: Path, sigma0: float) -> Any:
    import cma

    if state_path.exists():
        with open(state_path, "rb") as f:
            return pickle.load(f)
    opts = {"bounds": [0.0, 1.0], "seed": start.seed + 1, "verbose": -9, "tolx": 1e-3}
    return cma.CMAEvolutionStrategy(start.x0, sigma0, opts)


def _save(es: Any, state_path: Path) -> None:
    tmp = state_path.with_suffix(".tmp")
    with open(tmp, "wb") as f:
        pickle.dump(es, f)
    os.replace(tmp, state_path)


def search(
    cfg: GenerationConfig,
    params: dict[str, Parameter],
    fit: Sequence[int],
    ref: dict[int, Steps | None],
    identity: dict[str, Any],
    start: Start,
    budget: Budget,
    runner: EpisodeRunner,
    progress: bool = False,
) -> list[Entry]:
    """CMA-ES from `start` over `params` of `cfg`'s backend, scored on episodes `fit`
    against `ref` (run by `runner`); returns the search's log (resumed from `start.out_dir`
    when it holds the same search: same `identity`, start and seed; evaluations of a
    generation left unfinished stay in the log, and that generation is asked again)."""
    from tqdm import tqdm

    start.out_dir.mkdir(parents=True, exist_ok=True)
    log_path, state_path = start.out_dir / "evaluations.jsonl", start.out_dir / "cma.pkl"
    identity = {**identity, "start": start.number, "x0": start.x0, "cma_seed": start.seed}
    log = read_log(log_path)
    _check_same_search(log, identity, log_path)
    run_cfg = batched(cfg, len(fit))

    def evaluate(unit: Sequence[float], generation: int) -> float:
        cand_cfg, values = fitted_config(run_cfg, params, unit)
        t0 = time.perf_counter()
        value, terms = loss(ref, runner(cand_cfg, fit))
        entry = {**identity, "generation": generation, "unit": [float(u) for u in unit]}
        entry.update(values=values, loss=value, terms=terms, wall_s=time.perf_counter() - t0)
        entry.update(host=platform.node(), workers=runner.workers)
        log.append(entry)
        with open(log_path, "a") as f:
            f.write(json.dumps(entry) + "\n")
        return value

    bar = tqdm(
        total=budget.max_evaluations,
        initial=len(log),
        desc=f"calibrate start {start.number}",
        disable=not progress,
    )
    if not log:
        evaluate(start.x0, -1)
        bar.update(1)
    es = _optimizer(start, state_path, budget.sigma0)
    began = time.perf_counter()
    while len(log) < budget.max_evaluations and not es.stop():
        if budget.max_seconds is not None and time.perf_counter() - began > budget.max_seconds:
            break
        generation, candidates, losses = es.countiter, es.ask(), []
        for x in candidates:
            losses.append(evaluate(x, generation))
            bar.update(1)
            bar.set_postfix(loss=f"{losses[-1]:.3f}", best=f"{min(e['loss'] for e in log):.3f}")
        es.tell(candidates, losses)
        _save(es, state_path)
    bar.close()
    return log


def best_of_generations(log: list[Entry], count: int) -> list[Entry]:
    """The `count` lowest-loss evaluations, one per generation at most (the start point is
    generation −1): the candidates a search hands to the choose set, spread along its path
    rather than crowded at its end."""
    best: dict[int, Entry] = {}
    for e in log:
        g = e["generation"]
        if g not in best or e["loss"] < best[g]["loss"]:
            best[g] = e
    return sorted(best.values(), key=lambda e: e["loss"])[:count]


def starts(
    params: dict[str, Parameter],
    cfg: GenerationConfig,
    count: int,
    seed: int,
    out_dir: Path,
    say: Callable[[str], None] | None = None,
) -> list[Start]:
    """The searches of a run: start 0 at `cfg`'s values, start k ≥ 1 at a point drawn
    uniformly in the unit cube (seeded by `seed` and k); start k in `out_dir`/start-k."""
    import numpy as np

    x0 = [p.to_unit(p.current(cfg)) for p in params.values()]
    out = [Start(0, x0, seed, out_dir / "start-0")]
    for k in range(1, count):
        rng = np.random.default_rng([seed, k])
        point = [float(u) for u in rng.uniform(0.0, 1.0, len(params))]
        out.append(Start(k, point, seed + k, out_dir / f"start-{k}"))
    if say:
        say(f"{count} start(s): " + "; ".join(f"{s.number} at {s.x0}" for s in out))
    return out
