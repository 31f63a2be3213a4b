"""Calibration of a fast simulator to the reference (`drc calibrate`): fit a backend's own
options (`sim.mujoco.*`, `sim.warp.*`) so identical scripted episodes give the reference's
labels. Definitions (tool, scene, policy, camera) are never fitted: a backend swap swaps
simulators, not definitions.

The search: CMA-ES (the `cma` package) over the parameters of `PARAMETERS[backend]`, each
mapped to [0, 1] (log or linear between its bounds), started at the config's values (the
backend's defaults unless `--config` sets them: a fit can start from an earlier one). A
candidate is scored by `loss` on the calibration episodes (indices `first .. first + N − 1`),
all run as one batch where the backend batches (Warp: one world each). The reference's
labels are computed once per episode and cached on disk (`ReferenceCache`: keyed by the
reference config's digest and the episode index), so calibrations and validations share
them. The search is resumable: every evaluation is appended to `evaluations.jsonl` and the
optimizer's state is pickled after each generation (`cma.pkl`); a rerun with the same
arguments continues from there. The result is reported on validation episodes disjoint from
the calibration ones (default 0 .. 19, the episodes `drc agree` compares).

Episodes run without the camera (`camera=None`): no label the loss uses depends on it.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import platform
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from crossval.agreement import PER_STEP, episode_differences, summarize
from sims.config import ConfigError, GenerationConfig, parse_config
from sims.jsonio import write_json, write_text

# -- the parameters ---------------------------------------------------------------------


@dataclass(frozen=True)
class Parameter:
    """One fitted value: `option` is its dotted config path, with `[k]` for an element of a
    tuple option (e.g. "sim.mujoco.tool_solref[0]"); searched in [low, high], on a log scale
    if `log`; `meaning` says what it is physically."""

    option: str
    low: float
    high: float
    log: bool
    meaning: str
    unset: str | None = None
    """The field whose value applies while the option is None (e.g. tool.poissons_ratio)."""

    def current(self, cfg: GenerationConfig) -> float:
        """The value `cfg` simulates with (the `unset` field's while the option is None)."""
        value = get_option(cfg, self.option)
        if value is None and self.unset:
            value = get_option(cfg, self.unset)
        return float(value)

    def to_unit(self, value: float) -> float:
        """The value's place in [0, 1] between the bounds (clipped)."""
        if self.log:
            u = (math.log(value) - math.log(self.low)) / (math.log(self.high) - math.log(self.low))
        else:
            u = (value - self.low) / (self.high - self.low)
        return float(min(1.0, max(0.0, u)))

    def from_unit(self, u: float) -> float:
        u = float(min(1.0, max(0.0, u)))
        if self.log:
            return float(
                math.exp(math.log(self.low) + u * (math.log(self.high) - math.log(self.low)))
            )
        return float(self.low + u * (self.high - self.low))


PARAMETERS: dict[str, dict[str, Parameter]] = {
    "mujoco": {
        "youngs_scale": Parameter(
            "sim.mujoco.youngs_scale",
            0.6,
            1.6,
            True,
            "multiplier on the tool's E in MuJoCo only: the flex's effective stiffness (its "
            "Saint Venant–Kirchhoff law softens in compression; the trilinear flex, 8 control "
            "nodes, is stiffer than the 162-tet mesh)",
        ),
        "poissons_ratio": Parameter(
            "sim.mujoco.poissons_ratio",
            0.0,
            0.45,
            False,
            "the flex's Poisson ratio: how much the pressed tool bulges sideways",
            unset="tool.poissons_ratio",
        ),
        "damping": Parameter(
            "sim.mujoco.damping",
            1e-3,
            0.1,
            True,
            "flex elasticity damping, s: the tool's viscous relaxation time",
        ),
        "tool_timeconst": Parameter(
            "sim.mujoco.tool_solref[0]",
            0.002,
            0.02,
            True,
            "tool–block contact time constant, s (≥ 2 dt): how far the tool sinks into the "
            "block under load (stiffness ∝ 1 / timeconst²)",
        ),
        "tool_dampratio": Parameter(
            "sim.mujoco.tool_solref[1]",
            0.3,
            2.0,
            False,
            "tool–block contact damping ratio (1: critically damped)",
        ),
        "ground_timeconst": Parameter(
            "sim.mujoco.ground_solref[0]",
            0.002,
            0.02,
            True,
            "block–ground contact time constant, s: how the block sinks and rocks on the table",
        ),
        "impratio": Parameter(
            "sim.mujoco.impratio",
            1.0,
            100.0,
            True,
            "friction-to-normal impedance ratio: how stiff MuJoCo's soft friction is (how much "
            "a loaded contact creeps before it slides)",
        ),
    },
    "warp": {
        "youngs_scale": Parameter(
            "sim.warp.youngs_scale",
            0.6,
            1.6,
            True,
            "multiplier on the tool's E in Newton only: the stable neo-Hookean tool's "
            "effective stiffness",
        ),
        "poissons_ratio": Parameter(
            "sim.warp.poissons_ratio",
            0.0,
            0.45,
            False,
            "the tool's Poisson ratio in Newton: how much the pressed tool bulges sideways",
            unset="tool.poissons_ratio",
        ),
        "stiffness_damping": Parameter(
            "sim.warp.stiffness_damping",
            1e-3,
            0.1,
            True,
            "tool viscosity as a time, s (damping = this · Lamé μ)",
        ),
        "tool_contact_stiffness": Parameter(
            "sim.warp.tool_contact_stiffness",
            1e3,
            1e5,
            True,
            "tool particle–block contact stiffness ke, N/m per particle: how far the tool "
            "sinks into the block",
        ),
        "tool_contact_damping": Parameter(
            "sim.warp.tool_contact_damping",
            0.0,
            2.0,
            False,
            "tool particle–block contact damping kd, N·s/m per particle: how much a tool "
            "particle's approach to the block is resisted (Newton's default: none)",
        ),
        "contact_stiffness": Parameter(
            "sim.warp.contact_stiffness",
            1e4,
            1e6,
            True,
            "block–ground contact stiffness ke, N/m: how the block sinks and rocks on the table",
        ),
        "friction_epsilon": Parameter(
            "sim.warp.friction_epsilon",
            5e-4,
            5e-2,
            True,
            "slip speed, m/s, below which VBD smooths Coulomb friction: how much a loaded "
            "contact creeps before it slides",
        ),
        "contact_damping": Parameter(
            "sim.warp.contact_damping",
            0.0,
            100.0,
            False,
            "block–ground contact damping kd, N·s/m: how fast the block's rocking on the table "
            "dies out (Drake dissipates there by Hunt–Crossley, sim.drake.dissipation)",
        ),
    },
}
"""Per backend: parameter name (what `--params` takes) → what is fitted. Every option path is
in that backend's own options section."""

DEFAULT_PARAMS: dict[str, tuple[str, ...]] = {
    "mujoco": ("youngs_scale", "poissons_ratio", "damping", "tool_timeconst", "impratio"),
    "warp": ("youngs_scale", "tool_contact_stiffness", "contact_stiffness", "friction_epsilon"),
}
"""The parameters fitted when `--params` is not given."""

CALIBRATED_BACKENDS = tuple(PARAMETERS)


# -- the loss ---------------------------------------------------------------------------

LOSS_TERMS: dict[str, tuple[float, float]] = {
    "position_mm": (1.0, 1.0),
    "rotation_deg": (1.0, 0.5),
    "tool_force_n": (1.0, 0.1),
    "env_force_n": (1.0, 0.1),
    "tool_point_mm": (0.5, 2.0),
}
"""Metric → (weight, scale): the loss adds weight · mean / scale over the pooled per-step
differences (`crossval.agreement.episode_differences`; tool point over the steps where both
backends' tool touches the block)."""
REJECTION_PENALTY = 20.0
"""Added to the loss times the fraction of calibration episodes the candidate rejects (the
reference kept them): a candidate that blows up scores worse than any that runs."""
LENGTH_PENALTY = 2.0
"""Added times the mean |T_candidate − T_reference| / T_reference: an episode that ends
early (tool contact lost) is compared on fewer steps, which must not pay."""


def episode_terms(ref: dict[str, np.ndarray], cand: dict[str, np.ndarray]) -> dict[str, Any]:
    """`episode_differences(ref, cand)` plus `tool_point_mm` (per step where both touch)."""
    d = episode_differences(ref, cand)
    n = d["common_steps"]
    both = ref["tool_in_contact"][:n] & cand["tool_in_contact"][:n]
    d["tool_point_mm"] = 1e3 * np.linalg.norm(
        ref["tool_point"][:n][both] - cand["tool_point"][:n][both], axis=-1
    )
    return d


def loss(ref: dict[int, dict | None], cand: dict[int, dict | None]) -> tuple[float, dict]:
    """Loss of a candidate's episodes against the reference's (None: rejected), with its
    terms: Σ weight · mean / scale over LOSS_TERMS, plus REJECTION_PENALTY × the rejected
    fraction and LENGTH_PENALTY × the mean relative length difference. Episodes the
    reference rejected do not count."""
    kept = [i for i in ref if ref[i] is not None]
    if not kept:
        raise ValueError("the reference rejected every calibration episode")
    diffs = [episode_terms(ref[i], cand[i]) for i in kept if cand.get(i) is not None]
    rejected = sum(1 for i in kept if cand.get(i) is None) / len(kept)
    terms: dict[str, float] = {}
    total = REJECTION_PENALTY * rejected
    for key, (weight, scale) in LOSS_TERMS.items():
        pooled = np.concatenate([d[key] for d in diffs]) if diffs else np.zeros(0)
        mean = float(pooled.mean()) if len(pooled) else 0.0
        terms[key] = mean
        total += weight * mean / scale
    length = (
        float(np.mean([abs(d["steps_b"] - d["steps_a"]) / d["steps_a"] for d in diffs]))
        if diffs
        else 0.0
    )
    total += LENGTH_PENALTY * length
    terms.update(rejected_fraction=rejected, length_difference=length)
    return float(total), terms


# -- configs ----------------------------------------------------------------------------


def _split(option: str) -> tuple[str, int | None]:
    if option.endswith("]"):
        path, index = option[:-1].split("[")
        return path, int(index)
    return option, None


def get_option(cfg: GenerationConfig, option: str) -> Any:
    """The value at a dotted option path (`[k]`: element k of a tuple option)."""
    path, index = _split(option)
    node: Any = cfg
    for part in path.split("."):
        node = getattr(node, part)
    return node if index is None else node[index]


def with_values(cfg: GenerationConfig, values: dict[str, Any]) -> GenerationConfig:
    """`cfg` with options set (option path → value), validated like a config file; a value
    outside the option's allowed range raises ConfigError naming the field."""
    dump = cfg.model_dump(mode="json")
    data = {k: v for k, v in dump.items() if k in GenerationConfig.model_fields}
    for option, value in values.items():
        path, index = _split(option)
        *parents, leaf = path.split(".")
        node = data
        for part in parents:
            node = node[part]
        if index is None:
            node[leaf] = value
        else:
            items = list(node[leaf])
            items[index] = value
            node[leaf] = items
    return parse_config(GenerationConfig, data)


def resolve_params(backend: str, names: Sequence[str] | None) -> dict[str, Parameter]:
    """The parameters to fit (name → Parameter): `names`, or DEFAULT_PARAMS[backend]. Unknown
    backends and parameter names raise ConfigError naming what is known."""
    if backend not in PARAMETERS:
        raise ConfigError(
            f"--backend {backend!r} cannot be calibrated; calibrated backends: "
            f"{', '.join(CALIBRATED_BACKENDS)}"
        )
    table = PARAMETERS[backend]
    names = list(names) if names else list(DEFAULT_PARAMS[backend])
    unknown = [n for n in names if n not in table]
    if unknown:
        raise ConfigError(
            f"--params: unknown {backend} parameter(s) {', '.join(unknown)}; known: "
            f"{', '.join(table)}"
        )
    if len(set(names)) != len(names):
        raise ConfigError(f"--params names a parameter twice: {', '.join(names)}")
    return {n: table[n] for n in names}


def check_bounds(cfg: GenerationConfig, params: dict[str, Parameter]) -> None:
    """Refuse a parameter whose bounds the option does not allow (ConfigError with both)."""
    for name, p in params.items():
        if not p.low < p.high or (p.log and p.low <= 0):
            raise ConfigError(f"parameter {name}: bounds [{p.low}, {p.high}] are not a range")
        for bound in (p.low, p.high):
            try:
                with_values(cfg, {p.option: bound})
            except ConfigError as err:
                raise ConfigError(
                    f"parameter {name}: bound {bound} of [{p.low}, {p.high}] is outside "
                    f"`{p.option}`'s allowed range: {err}"
                ) from None


def fitted_config(
    cfg: GenerationConfig, params: dict[str, Parameter], unit: Sequence[float]
) -> tuple[GenerationConfig, dict[str, float]]:
    """The config at a point of the unit cube, and the values (name → value) it sets."""
    values = {n: p.from_unit(u) for (n, p), u in zip(params.items(), unit, strict=True)}
    return with_values(cfg, {params[n].option: v for n, v in values.items()}), values


# -- running episodes -------------------------------------------------------------------

Steps = dict[str, np.ndarray]


def run_episodes(cfg: GenerationConfig, indices: Sequence[int]) -> dict[int, Steps | None]:
    """Episodes `indices` of `cfg` on its backend, without the camera, batched as far as the
    backend allows: index → step arrays, or None when rejected."""
    from sims.backends.base import make_backend
    from sims.episode import run_batch
    from sims.scene import sample_episode

    backend = make_backend(cfg)
    out: dict[int, Steps | None] = {}
    try:
        specs = [sample_episode(cfg, i) for i in indices]
        size = backend.max_worlds
        for k in range(0, len(specs), size):
            for res in run_batch(backend, specs[k : k + size], None, cfg):
                out[res.spec.index] = res.steps if res.status == "ok" else None
    finally:
        backend.close()
    return out


def batched(cfg: GenerationConfig, episodes: int) -> GenerationConfig:
    """`cfg` advancing up to `episodes` Warp worlds in one batch (other backends unchanged:
    MuJoCo's threads give no speedup on few cores, docs/backends.md)."""
    if cfg.sim.backend == "warp":
        return with_values(cfg, {"sim.warp.worlds": max(1, episodes)})
    return cfg


class ReferenceCache:
    """The reference's labels of single episodes on disk: `root/<digest>/<index>.npz` (or
    `<index>.rejected.json`), `<digest>` the reference config's `sims.store.config_digest`, so
    any change that changes the data changes the key."""

    def __init__(self, root: str | Path, cfg: GenerationConfig):
        from sims.store import config_digest

        self.cfg = cfg
        self.digest = config_digest(cfg.model_dump(mode="json"))
        self.dir = Path(root) / self.digest
        self.dir.mkdir(parents=True, exist_ok=True)
        meta = self.dir / "config.json"
        if not meta.exists():
            write_json(meta, cfg.model_dump(mode="json"))

    def _paths(self, i: int) -> tuple[Path, Path]:
        return self.dir / f"{i:08d}.npz", self.dir / f"{i:08d}.rejected.json"

    def get(
        self, indices: Sequence[int], progress: Callable[[str], None] | None = None
    ) -> dict[int, Steps | None]:
        """Episode index → reference steps (None: the reference rejected it); episodes not on
        disk are simulated (one at a time) and stored first."""
        out: dict[int, Steps | None] = {}
        for i in indices:
            data, rejected = self._paths(i)
            if not data.exists() and not rejected.exists():
                t0 = time.perf_counter()
                steps = run_episodes(self.cfg, [i])[i]
                if steps is None:
                    write_json(rejected, {"index": i})
                else:
                    tmp = data.with_suffix(".tmp.npz")
                    np.savez(tmp, **steps)
                    os.replace(tmp, data)
                if progress:
                    progress(f"reference episode {i}: {time.perf_counter() - t0:.1f} s")
            if rejected.exists():
                out[i] = None
            else:
                with np.load(data) as z:
                    out[i] = {k: z[k] for k in z.files}
        return out


# -- the search -------------------------------------------------------------------------


@dataclass
class CalibrationResult:
    """What `calibrate` found: values (name → fitted value), the losses on the calibration
    episodes at the defaults and at the fit, evaluations made, and the log's path."""

    values: dict[str, float]
    unit: list[float]
    loss_before: float
    loss_after: float
    terms_before: dict[str, float]
    terms_after: dict[str, float]
    evaluations: int
    log: Path


def _read_log(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:  # a line cut short by an interruption
            break
    return out


def calibrate(
    cfg: GenerationConfig,
    params: dict[str, Parameter],
    calibration: Sequence[int],
    out_dir: Path,
    cache: ReferenceCache,
    max_evaluations: int = 200,
    max_seconds: float | None = None,
    seed: int = 0,
    sigma0: float = 0.25,
    progress: bool = False,
) -> CalibrationResult:
    """CMA-ES over `params` (unit cube) scoring candidates of `cfg`'s backend by `loss` on
    episodes `calibration` against `cache`'s reference. Resumes from `out_dir` (its
    `evaluations.jsonl` and `cma.pkl`) when they are there and hold the same search (same
    parameters, episodes, reference and starting config): evaluations of a generation left
    unfinished stay in the log (and may be the best) and that generation is asked again.
    Stops at `max_evaluations` (defaults' evaluation included; checked between generations,
    so the last generation is completed), after `max_seconds`, or when CMA-ES converges."""
    import cma
    from tqdm import tqdm

    out_dir.mkdir(parents=True, exist_ok=True)
    log_path, state_path = out_dir / "evaluations.jsonl", out_dir / "cma.pkl"
    ref = cache.get(calibration)
    run_cfg = batched(cfg, len(calibration))
    names = list(params)
    log = _read_log(log_path)
    from sims.store import config_digest

    start = config_digest(cfg.model_dump(mode="json"))
    search = {"params": names, "episodes": list(calibration), "reference_digest": cache.digest}
    search["start_digest"] = start
    for key, value in search.items():
        if log and key in log[0] and log[0][key] != value:
            raise ConfigError(
                f"{log_path} holds a search with {key} {log[0][key]}, not {value}: use another "
                "--out or remove it"
            )

    def evaluate(unit: Sequence[float], generation: int) -> float:
        cand_cfg, values = fitted_config(run_cfg, params, unit)
        t0 = time.perf_counter()
        value, terms = loss(ref, run_episodes(cand_cfg, calibration))
        entry = {
            **search,
            "generation": generation,
            "unit": [float(u) for u in unit],
            "values": values,
            "loss": value,
            "terms": terms,
            "wall_s": time.perf_counter() - t0,
        }
        log.append(entry)
        with open(log_path, "a") as f:
            f.write(json.dumps(entry) + "\n")
        return value

    x0 = [p.to_unit(p.current(cfg)) for p in params.values()]
    bar = tqdm(total=max_evaluations, initial=len(log), desc="calibrate", disable=not progress)
    if not log:
        evaluate(x0, -1)
        bar.update(1)
    if state_path.exists():
        with open(state_path, "rb") as f:
            es = pickle.load(f)
    else:
        es = cma.CMAEvolutionStrategy(
            x0,
            sigma0,
            {"bounds": [0.0, 1.0], "seed": seed + 1, "verbose": -9, "tolx": 1e-3},
        )
    started = time.perf_counter()
    while len(log) < max_evaluations and not es.stop():
        if max_seconds is not None and time.perf_counter() - started > max_seconds:
            break
        generation = es.countiter
        candidates = es.ask()
        losses = []
        for x in candidates:
            losses.append(evaluate(x, generation))
            bar.update(1)
            best = min(e["loss"] for e in log)
            bar.set_postfix(loss=f"{losses[-1]:.3f}", best=f"{best:.3f}")
        es.tell(candidates, losses)
        tmp = state_path.with_suffix(".tmp")
        with open(tmp, "wb") as f:
            pickle.dump(es, f)
        os.replace(tmp, state_path)
    bar.close()
    best = min(log, key=lambda e: e["loss"])
    return CalibrationResult(
        values=best["values"],
        unit=best["unit"],
        loss_before=log[0]["loss"],
        loss_after=best["loss"],
        terms_before=log[0]["terms"],
        terms_after=best["terms"],
        evaluations=len(log),
        log=log_path,
    )


# -- reporting --------------------------------------------------------------------------


def agreement(ref: dict[int, Steps | None], cand: dict[int, Steps | None]) -> dict[str, Any]:
    """`crossval.agreement.summarize` of the episodes both kept, with the loss and the
    tool point's mean difference."""
    both = [i for i in ref if ref[i] is not None and cand.get(i) is not None]
    diffs = [episode_terms(ref[i], cand[i]) for i in both]
    s = summarize(diffs)
    value, terms = loss(ref, cand)
    s["tool_point_mm"] = {"mean": terms["tool_point_mm"]}
    s["loss"] = value
    s["rejected"] = sorted(i for i in ref if ref[i] is not None and cand.get(i) is None)
    return s


PRESS_DEPTHS = (0.001, 0.003, 0.005)
"""m past first touch: the press test's depths (`sims.press`, bench/press.py)."""


def press_forces(cfg: GenerationConfig) -> list[float]:
    """The press test's force (N) at PRESS_DEPTHS on `cfg`'s backend."""
    from sims.backends.base import make_backend
    from sims.press import run_press

    backend = make_backend(cfg)
    try:
        return [run_press(backend, cfg, d).force for d in PRESS_DEPTHS]
    finally:
        backend.close()


def loss_curve(log_path: Path, out: Path, title: str) -> None:
    """PNG of each evaluation's loss and the best so far."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log = _read_log(log_path)
    y = np.array([e["loss"] for e in log])
    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=120)
    ax.plot(np.arange(len(y)), y, ".", ms=3, color="0.6", label="evaluation")
    ax.plot(np.arange(len(y)), np.minimum.accumulate(y), "-", color="C0", label="best so far")
    ax.axhline(y[0], color="C3", ls="--", lw=1, label="start")
    ax.set_yscale("log")
    ax.set_xlabel("evaluation")
    ax.set_ylabel("loss (calibration episodes)")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def press_curve(report: dict[str, Any], out: Path) -> None:
    """PNG of the press test's force against depth: reference, backend before and after."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p, ref, back = report["press"], report["reference"], report["backend"]
    depth = 1e3 * np.asarray(p["depths_m"])
    fig, ax = plt.subplots(figsize=(5, 3.6), dpi=120)
    for key, label, style in (
        (ref, f"{ref} (reference)", "k-o"),
        ("before", f"{back}, start", "C3--s"),
        ("after", f"{back}, calibrated", "C0-^"),
    ):
        ax.plot(depth, p[key], style, label=label, ms=5)
    ax.set_xlabel("press depth past first touch, mm")
    ax.set_ylabel("tool force, N")
    ax.set_title(f"press test: {back} before / after calibration")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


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


# -- the calibrated config file ---------------------------------------------------------


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _toml_tables(data: dict[str, Any], prefix: str = "") -> list[str]:
    scalars = {k: v for k, v in data.items() if not isinstance(v, dict) and v is not None}
    tables = {k: v for k, v in data.items() if isinstance(v, dict)}
    lines = []
    if scalars or not prefix:
        if prefix:
            lines.append(f"[{prefix}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in scalars.items()]
        lines.append("")
    for k, v in tables.items():
        lines += _toml_tables(v, f"{prefix}.{k}" if prefix else k)
    return lines


def _changed(data: dict[str, Any], default: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in data.items():
        if isinstance(v, dict):
            sub = _changed(v, default.get(k, {}))
            if sub:
                out[k] = sub
        elif v != default.get(k):
            out[k] = v
    return out


def calibrated_toml(
    cfg: GenerationConfig, header: Sequence[str], provenance: dict[str, Any], out: str
) -> str:
    """TOML text of the calibrated config: every generation field that differs from its
    default (the fitted options among them), `generate.out` set to `out`, and the
    provenance as a `[calibration]` table (read by `drc.config`, ignored by every run)."""
    data = _changed(cfg.model_dump(mode="json"), GenerationConfig().model_dump(mode="json"))
    data.setdefault("generate", {})["out"] = out
    data.pop("sim", None)
    sim = _changed(
        cfg.model_dump(mode="json")["sim"], GenerationConfig().sim.model_dump(mode="json")
    )
    sim["backend"] = cfg.sim.backend
    backend_opts = sim.pop(cfg.sim.backend, {})
    body = {k: v for k, v in data.items() if k != "generate"}
    ordered: dict[str, Any] = {}
    if "seed" in body:
        ordered["seed"] = body.pop("seed")
    ordered["sim"] = {**sim, cfg.sim.backend: backend_opts}
    ordered.update(body)
    ordered["generate"] = data["generate"]
    ordered["calibration"] = provenance
    lines = [f"# {h}" if h else "#" for h in header]
    return "\n".join(lines) + "\n" + "\n".join(_toml_tables(ordered)).rstrip() + "\n"


def platform_info() -> dict[str, str]:
    return {"python": platform.python_version(), "numpy": np.__version__}


# -- the whole run ----------------------------------------------------------------------


def run_calibration(
    cfg: GenerationConfig,
    backend: str,
    reference: str,
    episodes: int,
    out_dir: Path,
    config_out: Path,
    cache_dir: Path,
    first_episode: int = 1000,
    validation: int = 20,
    param_names: Sequence[str] | None = None,
    max_evaluations: int = 200,
    max_seconds: float | None = None,
    seed: int | None = None,
    press: bool = True,
    command: str = "",
    progress: bool = False,
) -> dict[str, Any]:
    """Fit `backend` to `reference` on episodes `first_episode .. + episodes − 1`, report
    before/after on validation episodes 0 .. validation − 1 (and the press test), write
    `out_dir`/{calibration.json, calibration.md, loss.png, press.png, config.json} and the
    calibrated config at `config_out`; return the report (calibration.json's content)."""
    from sims.backends.base import backend_class
    from sims.config import KNOWN_BACKENDS

    if reference not in KNOWN_BACKENDS:
        raise ConfigError(
            f"--reference {reference!r} is not known; known: {', '.join(KNOWN_BACKENDS)}"
        )
    if backend == reference:
        raise ConfigError(f"--backend and --reference are both {backend!r}: name two backends")
    params = resolve_params(backend, param_names)
    if episodes < 1:
        raise ConfigError(f"--episodes must be >= 1, got {episodes}")
    if validation < 0:
        raise ConfigError(f"--validation must be >= 0, got {validation}")
    calib = list(range(first_episode, first_episode + episodes))
    valid = list(range(validation))
    if set(calib) & set(valid):
        raise ConfigError(
            f"calibration episodes {calib[0]}..{calib[-1]} overlap the validation episodes "
            f"0..{validation - 1}: set --first-episode >= {validation}"
        )
    seed = cfg.seed if seed is None else seed
    cand_cfg = with_values(cfg, {"sim.backend": backend})
    ref_cfg = with_values(cfg, {"sim.backend": reference})
    check_bounds(cand_cfg, params)
    say = (lambda m: print(f"[calibrate] {m}", flush=True)) if progress else None
    cache = ReferenceCache(cache_dir, ref_cfg)
    t0 = time.perf_counter()
    cache.get(calib, say)
    t_ref = time.perf_counter() - t0

    t0 = time.perf_counter()
    result = calibrate(
        cand_cfg,
        params,
        calib,
        out_dir,
        cache,
        max_evaluations=max_evaluations,
        max_seconds=max_seconds,
        seed=seed,
        progress=progress,
    )
    t_search = time.perf_counter() - t0
    fitted, values = fitted_config(cand_cfg, params, result.unit)

    report: dict[str, Any] = {
        "backend": backend,
        "reference": reference,
        "versions": {
            backend: backend_class(backend).versions(),
            reference: backend_class(reference).versions(),
        },
        "reference_digest": cache.digest,
        "seed": cfg.seed,
        "cma_seed": seed,
        "calibration_episodes": calib,
        "validation_episodes": valid,
        "params": {
            n: {
                "option": p.option,
                "bounds": [p.low, p.high],
                "scale": "log" if p.log else "linear",
                "default": p.current(cand_cfg),
                "fitted": values[n],
                "meaning": p.meaning,
            }
            for n, p in params.items()
        },
        "loss_terms": {k: {"weight": w, "scale": s} for k, (w, s) in LOSS_TERMS.items()},
        "calibration": {
            "evaluations": result.evaluations,
            "loss_before": result.loss_before,
            "loss_after": result.loss_after,
            "terms_before": result.terms_before,
            "terms_after": result.terms_after,
        },
        "seconds": {"reference_calibration_episodes": t_ref, "search": t_search},
        "command": command,
        "commit": git_commit(),
        "platform": platform_info(),
    }
    if valid:
        t0 = time.perf_counter()
        ref_val = cache.get(valid, say)
        report["seconds"]["reference_validation_episodes"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        before = run_episodes(batched(cand_cfg, len(valid)), valid)
        after = run_episodes(batched(fitted, len(valid)), valid)
        report["seconds"]["validation_runs"] = time.perf_counter() - t0
        report["validation"] = {
            "before": agreement(ref_val, before),
            "after": agreement(ref_val, after),
        }
    if press:
        t0 = time.perf_counter()
        report["press"] = {
            "depths_m": list(PRESS_DEPTHS),
            reference: press_forces(ref_cfg),
            "before": press_forces(cand_cfg),
            "after": press_forces(fitted),
        }
        report["seconds"]["press"] = time.perf_counter() - t0

    out_dir.mkdir(parents=True, exist_ok=True)
    loss_curve(result.log, out_dir / "loss.png", f"{backend} fitted to {reference}")
    if press:
        press_curve(report, out_dir / "press.png")
    write_json(out_dir / "config.json", fitted.model_dump(mode="json"))
    write_json(out_dir / "calibration.json", report)
    write_text(out_dir / "calibration.md", markdown(report))
    config_out.parent.mkdir(parents=True, exist_ok=True)
    write_text(
        config_out,
        calibrated_toml(
            fitted, _header(report), _provenance(report), f"runs/calibrated-{backend}/data"
        ),
    )
    return report


def _provenance(report: dict[str, Any]) -> dict[str, Any]:
    """The `[calibration]` table of a calibrated config: scalars and flat lists only."""
    ref, back = report["reference"], report["backend"]
    prov: dict[str, Any] = {
        "reference": ref,
        "reference_versions": [f"{k} {v}" for k, v in report["versions"][ref].items()],
        "backend_versions": [f"{k} {v}" for k, v in report["versions"][back].items()],
        "reference_digest": report["reference_digest"],
        "seed": report["seed"],
        "cma_seed": report["cma_seed"],
        "calibration_episodes": report["calibration_episodes"],
        "validation_episodes": report["validation_episodes"],
        "fitted": list(report["params"]),
        "evaluations": report["calibration"]["evaluations"],
        "loss_before": round(report["calibration"]["loss_before"], 6),
        "loss_after": round(report["calibration"]["loss_after"], 6),
        "commit": report["commit"],
    }
    if "validation" in report:
        for when in ("before", "after"):
            v = report["validation"][when]
            prov[f"validation_{when}"] = [round(v[k]["mean"], 6) for k in PER_STEP]
        prov["validation_metrics"] = [*PER_STEP]
    return prov


def _header(report: dict[str, Any]) -> list[str]:
    back, ref = report["backend"], report["reference"]
    lines = [
        f"{back} calibrated to {ref} by `drc calibrate` (crossval/calibrate.py); the fitted "
        f"values are options of [sim.{back}] only.",
        f"Report: docs/results/calibration/README.md. Command: {report['command']}",
        "",
    ]
    for n, p in report["params"].items():
        lines.append(f"{p['option']} = {p['fitted']:.6g} (start {p['default']:.6g}): {n}")
    return lines


def markdown(report: dict[str, Any]) -> str:
    """The report as Markdown: fitted values, loss, validation before/after, press."""
    back, ref = report["backend"], report["reference"]
    c = report["calibration"]
    calib = report["calibration_episodes"]
    lines = [
        f"# {back} calibrated to {ref}",
        "",
        f"Calibration episodes {calib[0]}..{calib[-1]} ({len(calib)}), {c['evaluations']} "
        f"evaluations; loss {c['loss_before']:.3f} at the start → {c['loss_after']:.3f}.",
        "",
        "| parameter | option | start | fitted | bounds | meaning |",
        "|---|---|---|---|---|---|",
    ]
    for n, p in report["params"].items():
        lines.append(
            f"| {n} | `{p['option']}` | {p['default']:.4g} | {p['fitted']:.4g} | "
            f"[{p['bounds'][0]:g}, {p['bounds'][1]:g}] {p['scale']} | {p['meaning']} |"
        )
    if "validation" in report:
        v = report["validation"]
        lines += [
            "",
            f"Validation episodes 0..{len(report['validation_episodes']) - 1}: mean per-step "
            "difference to the reference (episodes both kept).",
            "",
            "| | position mm | rotation ° | tool force N | env force N | tool point mm | loss "
            "| rejected |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for when in ("before", "after"):
            s = v[when]
            lines.append(
                f"| {when} | {s['position_mm']['mean']:.3f} | {s['rotation_deg']['mean']:.3f} | "
                f"{s['tool_force_n']['mean']:.3f} | {s['env_force_n']['mean']:.3f} | "
                f"{s['tool_point_mm']['mean']:.2f} | {s['loss']:.3f} | "
                f"{len(s['rejected'])} |"
            )
    if "press" in report:
        p = report["press"]
        lines += [
            "",
            "Press test (sims/press.py), force N at "
            + ", ".join(f"{1e3 * d:g} mm" for d in p["depths_m"]),
            "",
            "| | " + " | ".join(f"{1e3 * d:g} mm" for d in p["depths_m"]) + " |",
            "|---|" + "---|" * len(p["depths_m"]),
        ]
        for key in (ref, "before", "after"):
            lines.append(f"| {key} | " + " | ".join(f"{f:.3f}" for f in p[key]) + " |")
    return "\n".join(lines) + "\n"
