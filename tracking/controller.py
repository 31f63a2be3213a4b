"""`drc track`: the greedy pivot force-tracking controller of paper Sec. VI-C, closed loop
against a simulator backend that stands in for the real robot, and its fixed-d baseline.

A trial is one rectangle pivot episode (`sims.scene.sample_episode`) whose friction lets the
block tip rather than slide. Both runs of a trial start alike: reset, then the episode's
own press (`policy.press_steps` actions of its scripted plan). Then, for `track.arc_steps`
steps, the gripper follows a clockwise arc about the pivot point P (the pivot vertex where
the press left it, world frame) by φ̇ = −arc / arc_steps per step while its distance d to P
(gripper-frame origin, the tool's top-face centre) is set anew each step:
- controller: candidates d_c = clip(d_prev + linspace(−d_step, d_step, samples),
  d0 + d_range); for each, the arc action (`arc_actions`), one model step from the current
  observation (tool cloud from the shared camera, block pose, vertex contacts from the pose,
  mass, μ, gravity in the gripper frame; `learning.predict`), contacts from the predicted
  block pose and the relaxed CQP's env forces; the candidate whose predicted total
  ‖Σ_k f_k‖ is closest to ν is executed: ν = m·g + target_offset (`track.target = "weight"`,
  the paper's) or the force measured after the press + target_offset ("press": a force the
  block bears at d0, so one the arc can reach).
- baseline: d = d0 (the distance after the press) throughout, open loop.
The simulator's own ground-force labels play the table's force sensor: the measured force
of a step is ‖Σ_v env_force_v‖ (mean over the control period), its error |measured − ν|.

Outputs in `track.out`: track.json (per trial and step: d, measured force, error, the
candidates and their predicted forces; summaries) and track.png (absolute force error vs
step, as the paper's figure).
"""

from __future__ import annotations

import contextlib
import json
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from learning.checkpoint import load_model
from sims.backends.base import Backend, StepResult, make_backend
from sims.camera import Camera
from sims.config import GenerationConfig
from sims.episode import Observation, run_episode
from sims.jsonio import jsonable, write_json
from sims.policies import contact_face
from sims.scene import MAX_VERTICES, EpisodeSpec, sample_episode
from sims.store import backend_settings
from tracking.config import TrackConfig

MAX_SCAN = 4000
"""Most sampled episodes looked at to find the trial blocks."""
D_LIMIT_TOL = 1e-9
"""m: a chosen d this close to an end of d0 + track.d_range counts as at the limit."""


# ----------------------------------------------------------------------------- trials
def tips_before_sliding(spec: EpisodeSpec, margin: float) -> bool:
    """A side push at the tool's height tips the block about its far bottom vertex before it
    slides when μ > lever / height (lever: CoM to pivot along x); with a `margin` factor."""
    v = spec.vertices_world(spec.block_pose0)
    lever = v[spec.pivot_vertex, 0] - spec.block_pose0[0]
    height = contact_face(spec.ee_pose0, spec.tool_size).centre[1]
    return bool(spec.mu_ground > margin * lever / max(height, 1e-9))


def face_below_top(spec: EpisodeSpec) -> float:
    """m along the contacted edge from its top end to the tool face's top end (negative: the
    tool overhangs the edge's top and would press its corner down)."""
    v = spec.vertices_world(spec.block_pose0)
    p0, p1 = v[spec.contact_edge], v[(spec.contact_edge + 1) % len(v)]
    top, bottom = (p0, p1) if p0[1] > p1[1] else (p1, p0)
    down = (bottom - top) / np.linalg.norm(bottom - top)
    face = contact_face(spec.ee_pose0, spec.tool_size).corners
    return float(((face - top) @ down).min())


def trial_config(cfg: GenerationConfig, tc: TrackConfig) -> GenerationConfig:
    """The generation config of the trials: `track.seed` and the trial shape."""
    scene = cfg.scene.model_copy(update={"shapes": (tc.shape,)})
    return cfg.model_copy(update={"seed": tc.seed, "scene": scene})


def trial_specs(cfg: GenerationConfig, tc: TrackConfig) -> list[EpisodeSpec]:
    """The first `track.trials` pivot episodes (from `track.first_episode` on) of the trial
    config that tip rather than slide and whose tool face lies below the edge's top."""
    tcfg = trial_config(cfg, tc)
    specs = []
    for index in range(tc.first_episode, tc.first_episode + MAX_SCAN):
        spec = sample_episode(tcfg, index)
        if spec.primitive != "pivot":
            continue
        if tips_before_sliding(spec, tc.friction_margin) and face_below_top(spec) >= tc.top_margin:
            specs.append(spec)
            if len(specs) == tc.trials:
                return specs
    raise ValueError(
        f"only {len(specs)} of {tc.trials} {tc.shape} pivot blocks in {MAX_SCAN} episodes tip "
        "before sliding; lower track.friction_margin or track.top_margin"
    )


def arc_actions(ee_pose: np.ndarray, pivot: np.ndarray, d: np.ndarray, dphi: float) -> np.ndarray:
    """Gripper deltas (C, 3) (world frame) that turn the gripper by dφ (rad, counter-clockwise
    positive) about the pivot point (2,) and put its origin at distance d (C,) m from it;
    the gripper's orientation turns by dφ as well."""
    ee = np.asarray(ee_pose, float)
    rel = ee[:2] - np.asarray(pivot, float)
    phi = np.arctan2(rel[1], rel[0]) + dphi
    d = np.atleast_1d(np.asarray(d, float))
    new = np.asarray(pivot, float) + d[:, None] * np.stack([np.cos(phi), np.sin(phi)])[None]
    return np.concatenate([new - ee[:2], np.full((len(d), 1), dphi)], -1)


def candidate_distances(d_prev: float, d0: float, tc: TrackConfig) -> np.ndarray:
    """Candidate d (samples,) m: d_prev ± d_step, clipped to d0 + d_range."""
    lo, hi = tc.d_range
    return np.clip(d_prev + np.linspace(-tc.d_step, tc.d_step, tc.samples), d0 + lo, d0 + hi)


def episode_metadata(spec: EpisodeSpec) -> dict[str, Any]:
    """The metadata the learning inputs read (as stored with a dataset episode)."""
    return {**spec.to_metadata(), "num_vertices": spec.num_vertices}


# ----------------------------------------------------------------------------- controller
def predicted_env_forces(
    spec: EpisodeSpec, pred: dict[str, np.ndarray], contact_height: float, rho: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Relaxed-CQP ground forces for C predicted states (`learning.predict.predict_one_step`):
    contacts are the polygon vertices within contact_height (m) of the ground for the
    predicted block pose. Returns forces (C, V, 2) N world, contact (C, V), infeasible (C,)."""
    from contactqp import solve_env_forces

    pose = pred["block_pose"]
    c = len(pose)
    world = np.stack([spec.vertices_world(p) for p in pose])
    padded = np.zeros((c, MAX_VERTICES, 2))
    padded[:, : spec.num_vertices] = world
    valid = np.arange(MAX_VERTICES) < spec.num_vertices
    contact = (padded[..., 1] <= contact_height) & valid
    full = np.full(c, 1.0)
    forces, infeasible = solve_env_forces(
        pose[:, :2],
        spec.mass * full,
        spec.mu_ground * full,
        spec.gravity * full,
        pred["tool_point"],
        pred["tool_force"],
        padded,
        contact,
        rho,
    )
    return forces * contact[..., None], contact, infeasible


class GreedyController:
    """Paper Sec. VI-C: per step, sample d, predict one step per candidate with the model and
    the CQP, pick the candidate whose predicted total env force is closest to the target."""

    def __init__(
        self,
        model: Any,
        norm: Any,
        spec: EpisodeSpec,
        tc: TrackConfig,
        contact_height: float,
        target: float | None,
        device: str = "cpu",
    ):
        """contact_height (m): ground tolerance of predicted poses; target: ν (N), None until
        the trial sets it (after the press)."""
        self.model, self.norm, self.spec, self.tc = model, norm, spec, tc
        self.contact_height, self.target, self.device = contact_height, target, device
        self.metadata = episode_metadata(spec)

    def decide(
        self, row: dict[str, np.ndarray], pivot: np.ndarray, d0: float, dphi: float
    ) -> dict[str, Any]:
        """Choose the next action from the observed step `row` (schema fields, world).

        Returns d (m) and action (3,) of the choice, its index `chosen`, and per candidate:
        candidates_d (C,), predicted_total (C,) N, predicted_block_pose (C, 3), infeasible
        (C,); `_actions` (C, 3) and `_inputs` (the model inputs) for inspection."""
        from learning.predict import observation_inputs, predict_one_step

        ee = row["ee_pose"]
        d_prev = float(np.linalg.norm(ee[:2] - pivot))
        ds = candidate_distances(d_prev, d0, self.tc)
        actions = arc_actions(ee, pivot, ds, dphi)
        inputs = observation_inputs(self.metadata, row, self.norm, self.contact_height)
        pred = predict_one_step(
            self.model, self.norm, inputs, ee, row["block_pose"], actions, self.device
        )
        forces, _, infeasible = predicted_env_forces(
            self.spec, pred, self.contact_height, self.tc.rho
        )
        total = np.linalg.norm(forces.sum(1), axis=-1)
        chosen = int(np.argmin(np.abs(total - self.target)))
        return {
            "d": float(ds[chosen]),
            "action": actions[chosen],
            "chosen": chosen,
            "candidates_d": ds,
            "predicted_total": total,
            "predicted_block_pose": pred["block_pose"],
            "infeasible": infeasible,
            "_actions": actions,
            "_inputs": inputs,
        }


# ----------------------------------------------------------------------------- closed loop
def measured_force(row: dict[str, np.ndarray]) -> float:
    """The table's force sensor: ‖Σ_v env_force_v‖ (N) of a schema row, mean over the period."""
    return float(np.linalg.norm(np.asarray(row["env_force"]).sum(0)))


class TrialPolicy:
    """One trial as a policy of the episode runner (`sims.episode.run_episode`): the
    episode's own press, then `track.arc_steps` arc steps whose d the controller chooses (the
    baseline keeps d0). `out` collects d0 (m), d_limits (m, d0 + d_range), pivot (2,) world,
    pivot_vertex, press_force (N, measured after the press), target (ν, N; with
    `track.target = "press"` press_force + target_offset unless given) and per arc step
    k = 1..: d (m, commanded), action, measured (N), error = |measured − target| (N),
    ee_pose, block_pose, tool_in_contact; the controller's also keeps each decision
    (`GreedyController.decide`) and `_observation` (the observed schema row)."""

    def __init__(
        self,
        cfg: GenerationConfig,
        spec: EpisodeSpec,
        tc: TrackConfig,
        target: float | None,
        controller: GreedyController | None,
    ):
        self.spec, self.tc, self.target, self.controller = spec, tc, target, controller
        self.press_steps = min(cfg.policy.press_steps, len(spec.actions))
        self.dphi = -tc.arc / tc.arc_steps
        self.pending: dict[str, Any] | None = None
        self.out: dict[str, Any] = {
            "d0": None,
            "pivot": None,
            "press_force": None,
            "target": target,
            "steps": [],
        }

    def __call__(self, obs: Observation) -> np.ndarray | None:
        row, state = obs.row, obs.state
        if self.pending is not None:  # the state the last arc action led to
            force = measured_force(row)
            self.pending.update(
                measured=force,
                error=abs(force - self.target),
                ee_pose=np.asarray(state.ee_pose).copy(),
                block_pose=np.asarray(state.block_pose).copy(),
                tool_in_contact=bool(state.tool_in_contact),
            )
            self.out["steps"].append(self.pending)
            self.pending = None
        if obs.t < self.press_steps:
            return self.spec.actions[obs.t]
        if obs.t == self.press_steps:
            self._start_arc(state, row)
        if obs.done or obs.t - self.press_steps >= self.tc.arc_steps:
            return None
        d0, pivot = self.out["d0"], self.out["pivot"]
        rec: dict[str, Any] = {}
        if self.controller is None:
            d = d0
            action = arc_actions(state.ee_pose, pivot, np.array([d0]), self.dphi)[0]
        else:
            observed = {**row, "tool_cloud": row["tool_cloud"].astype(np.float32)}
            decision = self.controller.decide(observed, pivot, d0, self.dphi)
            d, action = decision["d"], decision["action"]
            rec.update(decision)
            rec["_observation"] = observed
        rec.update(d=d, action=np.asarray(action))
        self.pending = rec
        return np.asarray(action, float)

    def _start_arc(self, state: StepResult, row: dict[str, np.ndarray]) -> None:
        spec, tc = self.spec, self.tc
        pivot_index = spec.pivot_vertex if tc.pivot < 0 else tc.pivot
        if pivot_index >= spec.num_vertices:
            raise ValueError(
                f"track.pivot = {tc.pivot}: the block has {spec.num_vertices} vertices"
            )
        pivot = spec.vertices_world(state.block_pose)[pivot_index]
        d0 = float(np.linalg.norm(state.ee_pose[:2] - pivot))
        self.out.update(
            d0=d0,
            d_limits=(d0 + tc.d_range[0], d0 + tc.d_range[1]),
            pivot=pivot,
            pivot_vertex=int(pivot_index),
            press_force=measured_force(row),
        )
        if self.target is None:
            self.target = self.out["press_force"] + tc.target_offset
            self.out["target"] = self.target
        if self.controller is not None:
            self.controller.target = self.target


def run_trial(
    backend: Backend,
    camera: Camera,
    cfg: GenerationConfig,
    spec: EpisodeSpec,
    tc: TrackConfig,
    target: float | None,
    controller: GreedyController | None = None,
) -> dict[str, Any]:
    """One closed-loop run (controller) or the fixed-d baseline (controller None) through
    the one episode runner (target ν in N; None: set after the press, `TrialPolicy`);
    returns `TrialPolicy.out` with `status` ("ok" or why it stopped early)."""
    policy = TrialPolicy(cfg, spec, tc, target, controller)
    result = run_episode(backend, spec, camera, cfg, policy)
    out = policy.out
    if result.status != "ok":
        out["status"] = result.reason if out["d0"] is not None else f"press: {result.reason}"
    elif out["d0"] is None:
        out["status"] = "press: the episode ended before the arc"
    elif len(out["steps"]) < tc.arc_steps:
        out["status"] = "tool lost contact"
    else:
        out["status"] = "ok"
    return out


def training_manifest(ckpt: dict[str, Any]) -> dict[str, Any]:
    """The manifest of the dataset the checkpoint was trained on ({} when not readable)."""
    info = Path(str(ckpt.get("dataset", {}).get("dataset", ""))) / "meta" / "info.json"
    return json.loads(info.read_text()) if info.is_file() else {}


def config_mismatch(cfg: GenerationConfig, manifest: dict[str, Any], backend: Backend) -> list[str]:
    """What differs between the trials and the training data: the tool, camera and
    policy.control_period sections, the backend and its settings."""
    if not manifest:
        return []
    data_cfg = manifest.get("config", {})
    mine = cfg.model_dump(mode="json")
    bad = [s for s in ("tool", "camera") if s in data_cfg and data_cfg[s] != mine[s]]
    if data_cfg.get("policy", {}).get("control_period") != mine["policy"]["control_period"]:
        bad.append("policy.control_period")
    theirs, ours = backend_settings(manifest, backend.name), jsonable(backend.settings())
    if manifest.get("backend") != backend.name:
        bad.append(f"backend ({manifest.get('backend')} → {backend.name})")
    elif theirs != ours:
        keys = sorted(k for k in set(theirs) | set(ours) if theirs.get(k) != ours.get(k))
        bad.append(f"backend settings ({', '.join(keys)})")
    return bad


def run_tracking(
    cfg: Any,
    tc: TrackConfig | None = None,
    backend: Backend | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run `track.trials` trials (controller, then baseline, from the same start) and, when
    `track.out` is set, write track.json and track.png there; returns the result dict.

    cfg: a `drc.config.Config` (its `track` section unless `tc` is given; an empty
    `track.checkpoint` means `<train.out>/best.pt`); backend: an open backend to reuse
    (built from `cfg.sim.backend` and closed here otherwise)."""
    import torch

    from learning.config import resolve_device

    tc = tc or cfg.track
    started = time.perf_counter()
    if tc.threads:
        torch.set_num_threads(tc.threads)
    device = str(resolve_device(tc.device))
    checkpoint = tc.checkpoint or str(Path(cfg.train.out) / "best.pt")

    model, norm, ckpt = load_model(checkpoint, device)
    contact_height = tc.contact_height or float(ckpt["train"]["contact_height"])
    specs = trial_specs(cfg, tc)
    tcfg = trial_config(cfg, tc)
    camera = Camera(cfg.camera)
    own = backend is None
    backend = backend or make_backend(cfg)
    settings = jsonable(backend.settings())
    manifest = training_manifest(ckpt)
    differs = config_mismatch(cfg, manifest, backend)
    if differs:
        log(f"note: the trials differ from the training data in {'; '.join(differs)}")
    trials = []
    try:
        for spec in specs:
            weight = tc.target == "weight"
            target = spec.mass * spec.gravity + tc.target_offset if weight else None
            t0 = time.perf_counter()
            ctrl = GreedyController(model, norm, spec, tc, contact_height, target, device)
            runs = {"controller": run_trial(backend, camera, tcfg, spec, tc, target, ctrl)}
            # the baseline tracks the same ν (its press is the controller's, step for step)
            target = runs["controller"]["target"]
            runs["baseline"] = run_trial(backend, camera, tcfg, spec, tc, target)
            trial = {
                "index": spec.index,
                "shape": spec.shape,
                "shape_params": spec.shape_params,
                "mass": spec.mass,
                "mu_ground": spec.mu_ground,
                "target": target,
                "seconds": time.perf_counter() - t0,
                **runs,
            }
            trial["summary"] = {k: _run_summary(v) for k, v in runs.items()}
            trials.append(trial)
            s = trial["summary"]
            log(
                f"trial {len(trials)}/{len(specs)} (episode {spec.index}, m {spec.mass:.3f} kg, "
                f"μ {spec.mu_ground:.2f}, ν {_n(target)} N, d0 "
                f"{_mm(runs['controller']['d0'])} mm): mean |F − ν| controller "
                f"{_n(s['controller']['mean_abs_error'])} N vs baseline "
                f"{_n(s['baseline']['mean_abs_error'])} N "
                f"[{runs['controller']['status']} / {runs['baseline']['status']}]"
            )
    finally:
        if own:
            backend.close()
    result = {
        "checkpoint": str(checkpoint),
        "checkpoint_step": int(ckpt["step"]),
        "trained_on": ckpt.get("dataset", {}).get("dataset", ""),
        "backend": backend.name,
        "backend_settings": settings,
        "training_backend": manifest.get("backend"),
        "training_backend_settings": manifest.get("backend_settings"),
        "differs_from_training": differs,
        "track": tc.model_dump(mode="json"),
        "contact_height_m": contact_height,
        "trials": trials,
        "summary": summarize(trials, tc.arc_steps),
        "definitions": {
            "measured": "‖Σ_v env_force_v‖ (N): the simulator's ground-force labels summed, "
            "mean over the control period (the table's force sensor)",
            "error": "|measured − ν| (N), ν = m·g + track.target_offset (track.target "
            "'weight') or the force measured after the press + track.target_offset ('press')",
            "at_d_limit": "share of the controller's steps whose d sits at an end of "
            "d0 + track.d_range (saturated)",
            "step": "arc step k = 1..arc_steps: the state after the k-th arc action",
            "d": "distance (m) from the gripper origin (tool top-face centre) to the pivot",
        },
        "seconds": time.perf_counter() - started,
    }
    if tc.out:
        write_report(result, tc.out)
        log(f"wrote {Path(tc.out) / 'track.json'} and track.png")
    return result


# ----------------------------------------------------------------------------- reports
def _mm(v: float | None) -> str:
    return "–" if v is None else f"{v * 1e3:.1f}"


def _n(v: float | None) -> str:
    return "–" if v is None else f"{v:.3f}"


def _run_summary(run: dict[str, Any]) -> dict[str, Any]:
    """One run's mean |error| (N), over its first and last third, the slope of a line fit
    (N/step), and for the controller the chosen candidate's predicted total force against
    the measured one (bias = mean(predicted − measured), N)."""
    err = np.array([s["error"] for s in run["steps"]])
    n = len(err)
    third = max(n // 3, 1)
    out: dict[str, Any] = {
        "steps": n,
        "mean_abs_error": float(err.mean()) if n else None,
        "first_third": float(err[:third].mean()) if n else None,
        "last_third": float(err[-third:].mean()) if n else None,
        "slope_n_per_step": float(np.polyfit(np.arange(n), err, 1)[0]) if n >= 2 else None,
    }
    if n and "chosen" in run["steps"][0]:
        gap = np.array([s["predicted_total"][s["chosen"]] - s["measured"] for s in run["steps"]])
        out["prediction_bias"] = float(gap.mean())
        out["prediction_abs_error"] = float(np.abs(gap).mean())
        lo, hi = run["d_limits"]
        d = np.array([s["d"] for s in run["steps"]])
        out["at_d_limit"] = float(((d <= lo + D_LIMIT_TOL) | (d >= hi - D_LIMIT_TOL)).mean())
    return out


def error_matrix(trials: list[dict[str, Any]], method: str, steps: int) -> np.ndarray:
    """|force error| (trials, steps) N of one method; NaN after a run stopped early."""
    out = np.full((len(trials), steps), np.nan)
    for i, t in enumerate(trials):
        e = [s["error"] for s in t[method]["steps"]][:steps]
        out[i, : len(e)] = e
    return out


def summarize(trials: list[dict[str, Any]], steps: int) -> dict[str, Any]:
    """Per method: mean |error| over all trials and steps, per trial, per step (mean over
    trials), first vs last third of the arc, and the slope of the per-step mean (N/step)."""
    res: dict[str, Any] = {}
    for method in ("controller", "baseline"):
        m = error_matrix(trials, method, steps)
        with _quiet_nanmean():
            per_step = np.nanmean(m, 0) if len(m) else np.zeros(0)
        ok = ~np.isnan(per_step)
        third = max(steps // 3, 1)
        res[method] = {
            "mean_abs_error": _f(np.nanmean(m)) if np.isfinite(m).any() else None,
            "per_trial": [t["summary"][method]["mean_abs_error"] for t in trials],
            "per_step": [_f(v) for v in per_step],
            "first_third": _f(np.nanmean(m[:, :third]))
            if np.isfinite(m[:, :third]).any()
            else None,
            "last_third": _f(np.nanmean(m[:, -third:]))
            if np.isfinite(m[:, -third:]).any()
            else None,
            "slope_n_per_step": _f(np.polyfit(np.flatnonzero(ok), per_step[ok], 1)[0])
            if ok.sum() >= 2
            else None,
        }
    limits = [t["summary"]["controller"].get("at_d_limit") for t in trials]
    limits = [v for v in limits if v is not None]
    res["controller"]["at_d_limit"] = float(np.mean(limits)) if limits else None
    c, b = res["controller"]["per_trial"], res["baseline"]["per_trial"]
    res["controller_better_trials"] = int(
        sum(1 for x, y in zip(c, b, strict=True) if x is not None and y is not None and x < y)
    )
    return res


@contextlib.contextmanager
def _quiet_nanmean() -> Iterator[None]:
    """Silences numpy's 'Mean of empty slice' warning for all-NaN columns."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def _f(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


def plot_errors(result: dict[str, Any], path: str | Path) -> Path:
    """track.png: |force error| vs arc step per trial (thin) and their mean (thick), the
    controller against the fixed-d baseline; right: signed error measured − ν."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    trials, steps = result["trials"], result["track"]["arc_steps"]
    ks = np.arange(1, steps + 1)
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    style = {
        "controller": ("greedy controller (ours)", "tab:blue"),
        "baseline": ("fixed d (baseline)", "tab:orange"),
    }
    for method, (label, color) in style.items():
        m = error_matrix(trials, method, steps)
        signed = np.full_like(m, np.nan)
        for i, t in enumerate(trials):
            e = [s["measured"] - t["target"] for s in t[method]["steps"]][:steps]
            signed[i, : len(e)] = e
        for row, srow in zip(m, signed, strict=True):
            axes[0].plot(ks, row, color=color, alpha=0.3, lw=0.8)
            axes[1].plot(ks, srow, color=color, alpha=0.3, lw=0.8)
        with _quiet_nanmean():
            axes[0].plot(ks, np.nanmean(m, 0), color=color, lw=2.2, label=label)
            axes[1].plot(ks, np.nanmean(signed, 0), color=color, lw=2.2, label=label)
    axes[0].set_ylabel("|‖Σ f_env‖ − ν| (N)")
    axes[0].set_title(f"Absolute force error, {len(trials)} trials")
    axes[1].axhline(0.0, color="k", lw=0.8)
    axes[1].set_ylabel("‖Σ f_env‖ − ν (N)")
    axes[1].set_title("Signed force error")
    for ax in axes:
        ax.set_xlabel("trajectory step")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_report(result: dict[str, Any], out_dir: str | Path) -> None:
    """track.json and track.png in `out_dir`."""
    out = Path(out_dir)
    write_json(out / "track.json", jsonable(result))
    plot_errors(result, out / "track.png")
