"""`drc evaluate`: per-horizon-step errors of the model, the Rigid baseline, the CQP and the
MLP env-force baseline on one test set (paper Sec. VI-A, Figs. 5–6).

Protocol. Every window of T+1 consecutive in-contact steps of the chosen episodes (the
checkpoint's held-out test episodes when the dataset is the training one, else all) is
rolled out from its first observation with the commanded actions. At horizon step k
(1..T) the predictions are compared with the labels of step t+k, in the world frame:
- block position error: ‖p̂_CoM − p*_CoM‖ in mm; rotation error |wrap(θ̂ − θ*)| in degrees.
  Model: the per-step Δ poses (gripper frame of the step before) composed onto the tracked
  pose at t. Rigid: the block keeps its pose relative to the gripper at t while the gripper
  follows the commanded actions (ee_{t+k} = ee_t + Σ a).
- tool point error ‖p̂ − p*‖ (mm), tool force error ‖f̂ − f*‖ (N): head T.
- env force error (N): the ground forces per vertex, f̂_v vs the label f*_v (zero where a
  vertex carries none), as the mean of ‖f̂_v − f*_v‖ over the vertices that are in contact
  in the label or in the prediction (a missed or spurious contact counts with its whole
  force). The same definition is applied to every method:
    cqp:  relaxed CQP (ρ) on the predicted pose (contacts: vertices within
          `contact_height` of the ground), predicted tool point and force;
    mlp:  the baseline head's forces at the 5 candidate vertices, kept at the vertices the
          predicted pose puts in contact;
    cqp_true_inputs: the CQP on the true pose, true tool point and force and the labelled
          contacts (the floor set by the CQP's quasi-static model itself).
  env_force_total: ‖Σ_v f̂_v − Σ_v f*_v‖, the table's total force (what a force plate sees).
Each metric is reported as mean, std and count over windows per step; the figures draw
half a standard deviation as error bars, as the paper's do.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from contactqp import solve_env_forces
from learning.config import EvaluateConfig
from learning.data import OBSERVATION_KEYS, Normalizer, WindowSet, build_windows, read_episodes
from sims.frames import compose, relative_pose, rotate_vectors, transform_points, wrap_angle
from sims.jsonio import write_json, write_text
from sims.scene import MAX_VERTICES

MM_PER_M = 1e3
DEG_PER_RAD = 180.0 / math.pi
PAPER_TARGETS = {
    "position_mm": 1.0,
    "rotation_deg": 0.5,
    "tool_point_mm": 6.0,
    "tool_force_n": 0.2,
    "env_force_n": 0.08,
}
"""Paper Sec. VI-A: mean errors over the horizon its method stays under."""
METRIC_METHODS = {
    "position_mm": ("model", "rigid"),
    "rotation_deg": ("model", "rigid"),
    "tool_point_mm": ("model",),
    "tool_force_n": ("model",),
    "env_force_n": ("cqp", "mlp", "cqp_true_inputs"),
    "env_force_total_n": ("cqp", "mlp", "cqp_true_inputs"),
    "contact_accuracy": ("model", "rigid"),
}
UNITS = {
    "position_mm": "mm",
    "rotation_deg": "°",
    "tool_point_mm": "mm",
    "tool_force_n": "N",
    "env_force_n": "N",
    "env_force_total_n": "N",
    "contact_accuracy": "",
}

DEFINITIONS = {
    "env_force_n": "mean over vertices in contact in the label or the prediction of "
    "‖f̂_v − f*_v‖ (N), per step; same for every method",
    "env_force_total_n": "‖Σ_v f̂_v − Σ_v f*_v‖ (N): total table force",
    "steps": "horizon step k = 1..H after the observed step t; errors at step t+k",
    "current": "step 0: the estimate at the observed step itself",
    "contact_accuracy": "fraction of polygon vertices whose contact flag from the "
    "predicted pose matches the label",
}
"""What the result's metrics mean (eval.json carries it)."""


# ----------------------------------------------------------------------------- prediction
def predict_windows(
    model: Any,
    ws: WindowSet,
    norm: Normalizer,
    horizon: int,
    device: str = "cpu",
    batch_size: int = 512,
) -> dict[str, np.ndarray]:
    """Roll the model out over every window; returns world-frame predictions (float64):
    block_pose (W, H+1, 3) (step 0 = tracked pose), tool_point, tool_force (W, H+1, 2),
    env_mlp (W, H+1, V, 2), ee_pose (W, H+1, 3) commanded gripper poses."""
    import torch

    model.eval()
    steps = ws.window_steps()[:, : horizon + 1]
    a = ws.arrays
    deltas, tools, envs = [], [], []
    with torch.no_grad():
        for s in range(0, len(steps), batch_size):
            idx = steps[s : s + batch_size]
            first = idx[:, 0]

            def t(key: str, rows: np.ndarray) -> torch.Tensor:
                return torch.as_tensor(a[key][rows]).to(device)

            l0 = model.encode({k: t(k, first) for k in OBSERVATION_KEYS})
            lat = model.rollout(l0, t("action", idx[:, :horizon]))
            out = model.heads(lat)
            deltas.append(out["delta"].cpu().double().numpy())
            tools.append(out["tool"].cpu().double().numpy())
            envs.append(out["env"].cpu().double().numpy())
    delta = norm.denorm("delta", np.concatenate(deltas))
    tool = np.concatenate(tools)
    point_ee = norm.denorm("tool_point", tool[..., :2])
    force_ee = norm.denorm("tool_force", tool[..., 2:])
    env_ee = norm.denorm("env_force", np.concatenate(envs))
    ee = commanded_ee(ws, horizon)
    th = ee[..., 2]
    block = np.zeros_like(ee)
    block[:, 0] = a["block_pose"][steps[:, 0]]
    for k in range(1, horizon + 1):
        dxz = rotate_vectors(th[:, k - 1], delta[:, k, None, :2])[:, 0]
        block[:, k, :2] = block[:, k - 1, :2] + dxz
        block[:, k, 2] = block[:, k - 1, 2] + delta[:, k, 2]
    return {
        "block_pose": block,
        "tool_point": transform_points(ee, point_ee[..., None, :])[..., 0, :],
        "tool_force": rotate_vectors(th, force_ee[..., None, :])[..., 0, :],
        "env_mlp": rotate_vectors(th, env_ee),
        "ee_pose": ee,
    }


def commanded_ee(ws: WindowSet, horizon: int) -> np.ndarray:
    """Gripper poses (W, H+1, 3): the tracked pose at t plus the commanded actions."""
    steps = ws.window_steps()[:, : horizon + 1]
    a = ws.arrays
    ee = np.repeat(a["ee_pose"][steps[:, :1]], horizon + 1, axis=1)
    ee[:, 1:] += np.cumsum(a["action_world"][steps[:, :horizon]], axis=1)
    return ee


def rigid_prediction(ws: WindowSet, horizon: int) -> np.ndarray:
    """Rigid baseline block poses (W, H+1, 3): fixed relative to the commanded gripper."""
    steps = ws.window_steps()[:, : horizon + 1]
    ee = commanded_ee(ws, horizon)
    rel = relative_pose(ee[:, 0], ws.arrays["block_pose"][steps[:, 0]])
    return compose(ee, np.broadcast_to(rel[:, None], ee.shape))


# ----------------------------------------------------------------------------- metrics
def _vertices_world(ws: WindowSet, steps: np.ndarray, poses: np.ndarray) -> np.ndarray:
    verts = ws.episodes["vertices"][ws.arrays["episode"][steps]]  # (W, K, V, 2)
    return transform_points(poses, verts)


def _valid(ws: WindowSet, steps: np.ndarray) -> np.ndarray:
    nv = ws.episodes["num_vertices"][ws.arrays["episode"][steps]]
    return np.arange(MAX_VERTICES) < nv[..., None]


def env_force_errors(
    pred: np.ndarray, true: np.ndarray, pred_contact: np.ndarray, true_contact: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per-step env-force errors (see module doc): mean over the union of predicted and
    labelled contacts of ‖f̂_v − f*_v‖ (NaN where the union is empty), and the total-force
    error ‖Σf̂ − Σf*‖. Inputs (..., V, 2) and (..., V); returns two arrays (...)."""
    union = pred_contact | true_contact
    diff = np.linalg.norm(pred - true, axis=-1)
    count = union.sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        per_vertex = np.where(count > 0, (diff * union).sum(-1) / count, np.nan)
    total = np.linalg.norm(
        (pred * union[..., None]).sum(-2) - (true * true_contact[..., None]).sum(-2), axis=-1
    )
    return per_vertex, total


def compute_errors(
    ws: WindowSet, pred: dict[str, np.ndarray], horizon: int, rho: float, contact_height: float
) -> dict[str, dict[str, np.ndarray]]:
    """Per-window, per-step errors (W, H+1) by metric and method for world-frame predictions
    (`predict_windows`' keys block_pose, tool_point, tool_force, env_mlp)."""
    a = ws.arrays
    steps = ws.window_steps()[:, : horizon + 1]
    true_pose = a["block_pose"][steps]
    valid = _valid(ws, steps)
    true_contact = a["vertex_contact"][steps] & valid
    true_env = a["env_force"][steps]
    mass, mu, grav = a["mass"][steps], a["mu"][steps], a["gravity"][steps]

    def pose_err(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos = np.linalg.norm(p[..., :2] - true_pose[..., :2], axis=-1) * MM_PER_M
        rot = np.abs(wrap_angle(p[..., 2] - true_pose[..., 2])) * DEG_PER_RAD
        return pos, rot

    rigid = rigid_prediction(ws, horizon)
    out: dict[str, dict[str, np.ndarray]] = {m: {} for m in METRIC_METHODS}
    for name, poses in (("model", pred["block_pose"]), ("rigid", rigid)):
        pos, rot = pose_err(poses)
        out["position_mm"][name], out["rotation_deg"][name] = pos, rot
        contact = (_vertices_world(ws, steps, poses)[..., 1] <= contact_height) & valid
        out["contact_accuracy"][name] = ((contact == true_contact) & valid).sum(-1) / valid.sum(-1)
        if name == "model":
            pred_contact, pred_vertices = contact, _vertices_world(ws, steps, poses)
    out["tool_point_mm"]["model"] = (
        np.linalg.norm(pred["tool_point"] - a["tool_point"][steps], axis=-1) * MM_PER_M
    )
    out["tool_force_n"]["model"] = np.linalg.norm(
        pred["tool_force"] - a["tool_force"][steps], axis=-1
    )
    cqp, infeasible = solve_env_forces(
        pred["block_pose"][..., :2],
        mass,
        mu,
        grav,
        pred["tool_point"],
        pred["tool_force"],
        pred_vertices,
        pred_contact,
        rho,
    )
    cqp_true, infeasible_true = solve_env_forces(
        true_pose[..., :2],
        mass,
        mu,
        grav,
        a["tool_point"][steps],
        a["tool_force"][steps],
        _vertices_world(ws, steps, true_pose),
        true_contact,
        rho,
    )
    mlp = pred["env_mlp"] * pred_contact[..., None]
    for name, forces, contact in (
        ("cqp", cqp, pred_contact),
        ("mlp", mlp, pred_contact),
        ("cqp_true_inputs", cqp_true, true_contact),
    ):
        per_vertex, total = env_force_errors(forces, true_env, contact, true_contact)
        out["env_force_n"][name] = per_vertex
        out["env_force_total_n"][name] = total
    out["_cqp"] = {"infeasible": infeasible, "infeasible_true_inputs": infeasible_true}
    return out


def _summary(x: np.ndarray) -> dict[str, list]:
    """mean/std/n over windows (axis 0) per step, ignoring NaN; x (W, K)."""
    ok = ~np.isnan(x)
    n = ok.sum(0)
    with np.errstate(invalid="ignore"):
        mean = np.where(n > 0, np.nansum(x, 0) / np.maximum(n, 1), np.nan)
        var = np.where(n > 0, np.nansum((x - mean) ** 2, 0) / np.maximum(n, 1), np.nan)
    return {
        "mean": [_f(v) for v in mean],
        "std": [_f(v) for v in np.sqrt(var)],
        "n": [int(v) for v in n],
    }


def _f(v: float) -> float | None:
    return None if not np.isfinite(v) else float(v)


def summarize(
    errors: dict[str, dict[str, np.ndarray]], rows: np.ndarray | None = None
) -> dict[str, Any]:
    """Per-step statistics for steps 1..H, the horizon mean and step 0 (current estimate)."""
    res: dict[str, Any] = {"steps": {}, "horizon_mean": {}, "current": {}}
    for metric, methods in METRIC_METHODS.items():
        for d in res.values():
            d[metric] = {}
        for m in methods:
            x = errors[metric][m]
            x = x if rows is None else x[rows]
            res["steps"][metric][m] = _summary(x[:, 1:])
            flat = x[:, 1:].reshape(-1)
            flat = flat[~np.isnan(flat)]
            res["horizon_mean"][metric][m] = {
                "mean": _f(flat.mean()) if len(flat) else None,
                "std": _f(flat.std()) if len(flat) else None,
            }
            cur = x[:, 0][~np.isnan(x[:, 0])]
            res["current"][metric][m] = _f(cur.mean()) if len(cur) else None
    return res


# ----------------------------------------------------------------------------- driver
def _choose_episodes(
    ckpt: dict[str, Any], info: dict[str, Any], split: str, root: str
) -> tuple[str, list[int] | None]:
    same = info.get("config_digest", "") == ckpt["dataset"].get("config_digest", "")
    if split == "auto":
        split = "test" if same else "all"
    if split == "all":
        return split, None
    if not same:
        raise ValueError(
            f"split {split!r} names the checkpoint's episode split, but {root} is not the "
            "dataset it was trained on; use split 'all'"
        )
    return split, list(ckpt["split"][split])


def resolve_evaluate(config: EvaluateConfig, train_out: str | Path) -> EvaluateConfig:
    """The `[evaluate]` settings made concrete, for `drc evaluate`, `drc quickstart` and
    `drc crossval` alike: an empty `checkpoint` is `<train_out>/best.pt`, an empty `out`
    is `<checkpoint dir>/eval`, and `device` "auto" the CUDA device if there is one, else
    the CPU (an unavailable CUDA device is refused)."""
    from learning.checkpoint import BEST_NAME
    from learning.config import resolve_device

    checkpoint = Path(config.checkpoint or Path(train_out) / BEST_NAME)
    return config.model_copy(
        update={
            "checkpoint": str(checkpoint),
            "out": config.out or str(checkpoint.parent / "eval"),
            "device": str(resolve_device(config.device)),
        }
    )


def _windows(
    ckpt: dict[str, Any],
    dataset: str,
    config: EvaluateConfig,
    horizon: int,
    norm: Normalizer,
    verify: bool,
) -> tuple[Any, list, str, WindowSet]:
    """(Dataset, episodes, split name, windows) to evaluate on: the split `config.split`
    chooses (`_choose_episodes`), windows built as in training, at most `max_windows`."""
    tc = ckpt["train"]
    ds, eps = read_episodes(dataset, verify=verify)
    split, keep = _choose_episodes(ckpt, ds.info, config.split, dataset)
    if keep is not None:
        wanted = set(keep)
        eps = [e for e in eps if e.metadata["index"] in wanted]
    if not eps:
        raise ValueError(f"no episodes of split {split!r} in {dataset}")
    ws = build_windows(
        eps, horizon, norm, float(tc["contact_height"]), float(tc.get("max_force", 0.0))
    )
    if config.max_windows and len(ws) > config.max_windows:
        pick = np.random.default_rng(0).choice(len(ws), config.max_windows, replace=False)
        ws.starts = np.sort(ws.starts[pick])
    if not len(ws):
        raise ValueError(f"{dataset} ({split}) has no windows of {horizon + 1} in-contact steps")
    return ds, eps, split, ws


def evaluate(
    checkpoint: str | Path,
    config: EvaluateConfig | None = None,
    log: Callable[[str], None] = print,
    verify: bool = True,
) -> dict[str, Any]:
    """Evaluate `checkpoint` per `config` (`EvaluateConfig`; `config.checkpoint` is not read
    here, see `resolve_evaluate`); writes eval.json, eval.md and figures to `config.out` (if
    set) and returns the result dict (see `format_table`).

    config.dataset: empty = the one the checkpoint trained on; config.contact_height (m):
    ground-contact tolerance applied to predicted poses (CQP, MLP masking), 0 = the one the
    model was trained with (which builds its inputs); config.horizon: 0 = the training
    horizon. verify: check the dataset as every reader does (`sims.store.Dataset`)."""
    import torch

    from learning.checkpoint import load_checkpoint
    from learning.config import resolve_device
    from learning.model import build_model

    config = config or EvaluateConfig()
    device = str(resolve_device(config.device))
    started = time.perf_counter()
    ckpt = load_checkpoint(checkpoint, map_location=device)
    tc = ckpt["train"]
    dataset = str(config.dataset or tc["dataset"])
    horizon = config.horizon or int(tc["horizon"])
    rho = config.rho
    norm = Normalizer.from_dict(ckpt["normalization"])
    model = build_model(tc).to(device)
    model.load_state_dict(ckpt["model"])
    ds, eps, split, ws = _windows(ckpt, dataset, config, horizon, norm, verify)
    with torch.no_grad():
        pred = predict_windows(model, ws, norm, horizon, device, config.batch_size)
    contact_height = config.contact_height or float(tc["contact_height"])
    errors = compute_errors(ws, pred, horizon, rho, contact_height)
    prims = ws.primitive_of_windows()
    result: dict[str, Any] = {
        "checkpoint": str(checkpoint),
        "checkpoint_step": int(ckpt["step"]),
        "dataset": dataset,
        "backend": ds.info.get("backend", ""),
        "trained_on": ckpt["dataset"].get("dataset", ""),
        "split": split,
        "episodes": len(eps),
        "windows": len(ws),
        "horizon": horizon,
        "rho": rho,
        "contact_height_m": contact_height,
        "windows_by_primitive": {p: int((prims == p).sum()) for p in sorted(set(prims))},
        "windows_dropped_max_force": ws.meta.get("windows_dropped_max_force", 0),
        "max_force_n": float(tc.get("max_force", 0.0)),
        "cqp_infeasible_fraction": float(errors["_cqp"]["infeasible"][:, 1:].mean()),
        "cqp_true_inputs_infeasible_fraction": float(
            errors["_cqp"]["infeasible_true_inputs"][:, 1:].mean()
        ),
        **summarize(errors),
        "by_primitive": {p: summarize(errors, prims == p) for p in sorted(set(prims))},
        "paper_targets": PAPER_TARGETS,
        "definitions": DEFINITIONS,
        "seconds": time.perf_counter() - started,
    }
    if config.out:
        write_report(result, config.out)
        log(f"wrote {Path(config.out) / 'eval.json'}, eval.md and figures")
    return result


# ----------------------------------------------------------------------------- reports
def _cell(stats: dict[str, list], k: int, digits: int) -> str:
    m, s = stats["mean"][k], stats["std"][k]
    return "–" if m is None else f"{m:.{digits}f} ± {s:.{digits}f}"


TABLE_COLUMNS = (
    ("position_mm", "model", "pos. model (mm)", 3),
    ("position_mm", "rigid", "pos. Rigid (mm)", 3),
    ("rotation_deg", "model", "rot. model (°)", 3),
    ("rotation_deg", "rigid", "rot. Rigid (°)", 3),
    ("tool_point_mm", "model", "tool pt (mm)", 2),
    ("tool_force_n", "model", "tool force (N)", 3),
    ("env_force_n", "cqp", "env CQP (N)", 3),
    ("env_force_n", "mlp", "env MLP (N)", 3),
    ("env_force_n", "cqp_true_inputs", "env CQP true in. (N)", 3),
)


def format_table(result: dict[str, Any]) -> str:
    """Markdown table: one row per horizon step (mean ± std), the horizon mean, the
    paper's targets."""
    head = "| step | " + " | ".join(c[2] for c in TABLE_COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(TABLE_COLUMNS) + 1)]
    for k in range(result["horizon"]):
        cells = [_cell(result["steps"][m][meth], k, d) for m, meth, _, d in TABLE_COLUMNS]
        lines.append(f"| {k + 1} | " + " | ".join(cells) + " |")
    means = []
    for m, meth, _, d in TABLE_COLUMNS:
        hm = result["horizon_mean"][m][meth]
        means.append("–" if hm["mean"] is None else f"**{hm['mean']:.{d}f}**")
    lines.append("| mean | " + " | ".join(means) + " |")
    targets = [
        f"< {PAPER_TARGETS[m]}" if m in PAPER_TARGETS and meth in ("model", "cqp") else ""
        for m, meth, _, _ in TABLE_COLUMNS
    ]
    lines.append("| paper | " + " | ".join(targets) + " |")
    return "\n".join(lines)


def format_report(result: dict[str, Any]) -> str:
    """The Markdown report: provenance, the table, per-primitive horizon means."""
    lines = [
        f"# Evaluation of `{result['checkpoint']}` (step {result['checkpoint_step']})",
        "",
        f"Dataset `{result['dataset']}` ({result['backend']}), split **{result['split']}**: "
        f"{result['episodes']} episodes, {result['windows']} windows "
        f"({', '.join(f'{k} {v}' for k, v in result['windows_by_primitive'].items())}), "
        f"horizon {result['horizon']}; {result['windows_dropped_max_force']} windows with "
        f"force labels over {result['max_force_n']:g} N left out. Trained on "
        f"`{result['trained_on']}`. CQP relaxed, "
        f"ρ = {result['rho']:g}; contacts: vertices within "
        f"{result['contact_height_m'] * 1e3:g} mm of the ground; infeasible "
        f"{100 * result['cqp_infeasible_fraction']:.1f} % (true inputs "
        f"{100 * result['cqp_true_inputs_infeasible_fraction']:.1f} %).",
        "",
        format_table(result),
        "",
        "Env force error: " + result["definitions"]["env_force_n"] + ".",
        "",
        "## Horizon mean by primitive",
        "",
        "| primitive | " + " | ".join(c[2] for c in TABLE_COLUMNS) + " |",
        "|" + "---|" * (len(TABLE_COLUMNS) + 1),
    ]
    for p, r in result["by_primitive"].items():
        cells = []
        for m, meth, _, d in TABLE_COLUMNS:
            v = r["horizon_mean"][m][meth]["mean"]
            cells.append("–" if v is None else f"{v:.{d}f}")
        lines.append(f"| {p} | " + " | ".join(cells) + " |")
    cur = result["current"]
    lines += [
        "",
        "Step 0 (estimate at the observed step): tool point "
        f"{_num(cur['tool_point_mm']['model'], 2)} mm, tool force "
        f"{_num(cur['tool_force_n']['model'], 3)} N, env CQP "
        f"{_num(cur['env_force_n']['cqp'], 3)} N, env MLP "
        f"{_num(cur['env_force_n']['mlp'], 3)} N.",
        "",
    ]
    return "\n".join(lines)


def _num(v: float | None, d: int) -> str:
    return "–" if v is None else f"{v:.{d}f}"


PLOT_STYLE = {
    "model": ("ours", "tab:blue"),
    "rigid": ("Rigid", "tab:gray"),
    "cqp": ("ours (CQP)", "tab:red"),
    "mlp": ("MLP", "tab:orange"),
    "cqp_true_inputs": ("CQP, true inputs", "tab:green"),
}


FIGURE_DPI = 120
MOTION_PANELS = (
    ("position_mm", "Object position error (mm)"),
    ("rotation_deg", "Object rotation error (°)"),
    ("env_force_n", "Extrinsic force error (N)"),
)
"""motion.png's panels: (metric, title); bars per method but the CQP on true inputs."""


def _pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend (files only, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _means(values: list[float | None]) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], float)


def motion_figure(result: dict[str, Any]) -> Any:
    """The paper's Fig. 5 style Figure: per MOTION_PANELS metric, one bar per horizon step
    and method (height: mean error, error bar: ½ std), the baselines beside the model."""
    plt = _pyplot()
    ks = np.arange(1, result["horizon"] + 1)
    fig, axes = plt.subplots(1, len(MOTION_PANELS), figsize=(12, 3.6))
    for ax, (metric, title) in zip(axes, MOTION_PANELS, strict=True):
        methods = [m for m in METRIC_METHODS[metric] if m != "cqp_true_inputs"]
        width = 0.8 / len(methods)
        for i, m in enumerate(methods):
            st = result["steps"][metric][m]
            label, color = PLOT_STYLE[m]
            ax.bar(
                ks + (i - (len(methods) - 1) / 2) * width,
                _means(st["mean"]),
                width,
                yerr=_means(st["std"]) / 2,
                label=label,
                color=color,
                capsize=3,
            )
        ax.set_title(title)
        ax.set_xlabel("prediction horizon step")
        ax.set_xticks(ks)
        ax.legend(fontsize=8)
        ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return fig


def tool_figure(result: dict[str, Any]) -> Any:
    """The tool-contact Figure: point error (mm, left axis) and force error (N, right
    axis) of the model per horizon step, error bars ½ std."""
    plt = _pyplot()
    ks = np.arange(1, result["horizon"] + 1)
    fig, ax = plt.subplots(figsize=(5, 3.6))
    axes = (ax, ax.twinx())
    curves = (
        ("tool_point_mm", -0.05, "#398747", "o", "contact point (mm)", "tool contact point"),
        ("tool_force_n", 0.05, "#a2449a", "s", "contact force (N)", "tool contact force"),
    )
    for a, (metric, shift, color, marker, label, what) in zip(axes, curves, strict=True):
        st = result["steps"][metric]["model"]
        a.errorbar(
            ks + shift,
            _means(st["mean"]),
            yerr=_means(st["std"]) / 2,
            color=color,
            marker=marker,
            capsize=3,
            label=label,
        )
        a.set_ylabel(f"{what} error ({UNITS[metric]})", color=color)
    ax.set_xlabel("prediction horizon step")
    ax.set_xticks(ks)
    handles = [h for a in axes for h in a.get_legend_handles_labels()[0]]
    ax.legend(handles, [h.get_label() for h in handles], fontsize=8, loc="upper left")
    ax.set_title("Tool contact prediction")
    fig.tight_layout()
    return fig


def plot_figures(result: dict[str, Any], out_dir: str | Path) -> list[Path]:
    """motion.png (`motion_figure`) and tool.png (`tool_figure`) in `out_dir`."""
    plt = _pyplot()
    paths = []
    for name, make in (("motion.png", motion_figure), ("tool.png", tool_figure)):
        fig = make(result)
        paths.append(Path(out_dir) / name)
        fig.savefig(paths[-1], dpi=FIGURE_DPI)
        plt.close(fig)
    return paths


def write_report(result: dict[str, Any], out_dir: str | Path) -> None:
    """eval.json, eval.md, motion.png and tool.png in `out_dir`."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / "eval.json", result)
    write_text(out_dir / "eval.md", format_report(result))
    plot_figures(result, out_dir)
