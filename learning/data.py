"""Horizon windows of in-contact transitions, in the end-effector (gripper) frame.

A window starts at step t of an episode and covers steps t..t+T (T = horizon) whose
`tool_in_contact` are all true, so every one of its T transitions is an in-contact one.
Everything the model sees or predicts is in the gripper frame of its own step
(`sims.frames.ee_frame_labels`): step s's cloud, block vertices, gravity, tool point and
force and env forces in the frame at s; transition s → s+1's action and block delta in
the frame at s. World-frame arrays are kept alongside for evaluation (CQP, baselines).

Normalization (`Normalizer`) comes from statistics of the gripper-frame fields over the
training dataset's in-contact steps (`dataset_stats`; or over its training windows,
`window_stats`) and travels with the checkpoint, so a model evaluated on another dataset
normalizes it the way it was trained:
- cloud points and block vertices share one affine map for x, z: centre = tool-cloud
  mean, one isotropic scale = RMS of the tool-cloud x, z std (the tool's size), so their
  relative geometry is kept; cloud y (depth) is standardized on its own;
- every other input and target component is standardized by its field's mean and std;
- mass and μ are centred and scaled by the generation config's sampling range.
Std values are floored (named constants per unit) so degenerate fields do not blow up.

Block vertex features (|V| × 4 as in the paper, planar): (x, z, contact, valid) per
vertex with x, z the vertex in the gripper frame (normalized), contact = 1 where the
vertex is within `contact_height` of the ground (z = 0) for the tracked pose (geometry,
as in the paper, not the force label), valid = 1 for the polygon's vertices and 0 for the
padding to MAX_VERTICES (padding rows are also masked out of the max-pool).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from learning.config import TrainConfig
from sims.frames import ee_frame_labels, transform_points
from sims.scene import MAX_VERTICES
from sims.store import Dataset, RunningStats

STANDARD_GRAVITY = 9.81
"""m/s²: the gravity input is the unit direction times g / STANDARD_GRAVITY."""
LENGTH_STD_FLOOR = 1e-5
"""m: smallest std used to standardize a length component."""
ANGLE_STD_FLOOR = 1e-5
"""rad: smallest std used to standardize an angle component."""
FORCE_STD_FLOOR = 1e-4
"""N: smallest std used to standardize a force component."""
UNITLESS_STD_FLOOR = 1e-3
"""Smallest std used for unitless components (gravity direction, mass/μ ranges)."""
VERTEX_FEATURES = 4
"""Per-vertex input: x, z (gripper frame, normalized), contact flag, valid flag."""
GLOBAL_FEATURES = 4
"""Per-step global input: mass, μ, gravity x, gravity z (gripper frame), normalized."""
SPLITS = ("train", "val", "test")
NORMALIZED_STD_BAND = (0.1, 10.0)
"""A normalized target component whose std over the training windows falls outside this
band means the statistics do not describe the data (e.g. outlier labels)."""
CONSTANT_STD = 1e-6
"""Normalized std below this: a constant component (std at its floor), not checked."""

STEP_FIELDS_READ = (
    "ee_pose",
    "action",
    "block_pose",
    "vertex_contact",
    "env_force",
    "tool_force",
    "tool_point",
    "tool_in_contact",
    "tool_cloud",
)


@dataclass
class Normalizer:
    """Per-quantity centre and scale: normalized = (x − mean) / scale, componentwise.

    Keys: cloud (3,), vertex (2,), gravity (2,), mass (1,), mu (1,), action (3,),
    delta (3,), tool_point (2,), tool_force (2,), env_force (2,)."""

    mean: dict[str, np.ndarray]
    scale: dict[str, np.ndarray]

    def norm(self, key: str, x: np.ndarray) -> np.ndarray:
        return (x - self.mean[key]) / self.scale[key]

    def denorm(self, key: str, x: np.ndarray) -> np.ndarray:
        return x * self.scale[key] + self.mean[key]

    def to_dict(self) -> dict[str, dict[str, list[float]]]:
        """JSON/`weights_only`-safe form (lists of floats)."""
        return {
            k: {"mean": self.mean[k].tolist(), "scale": self.scale[k].tolist()} for k in self.mean
        }

    @classmethod
    def from_dict(cls, d: dict[str, dict[str, Sequence[float]]]) -> Normalizer:
        return cls(
            {k: np.asarray(v["mean"], np.float64) for k, v in d.items()},
            {k: np.asarray(v["scale"], np.float64) for k, v in d.items()},
        )

    @classmethod
    def from_stats(
        cls,
        stats: dict[str, dict[str, Any]],
        config: dict[str, Any],
        episodes_meta: Sequence[dict] = (),
    ) -> Normalizer:
        """From statistics of the gripper-frame fields (`dataset_stats` or `window_stats`)
        and a dataset's generation config (JSON dict: the mass and μ sampling ranges, else
        the range of the episodes' values)."""

        def get(name: str, floor: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
            s = stats.get(name)
            if not s or not s.get("count"):
                raise ValueError(
                    f"no statistics for `{name}`: the episodes hold no in-contact step to "
                    "normalize with (generate more episodes, or check tool contact)"
                )
            mean = np.asarray(s["mean"], np.float64)
            return mean, np.maximum(np.asarray(s["std"], np.float64), floor)

        mean: dict[str, np.ndarray] = {}
        scale: dict[str, np.ndarray] = {}
        c_mean, c_std = get("tool_cloud_ee", LENGTH_STD_FLOOR)
        iso = float(np.sqrt(np.mean(c_std[[0, 2]] ** 2)))
        mean["cloud"], scale["cloud"] = c_mean, np.array([iso, c_std[1], iso])
        mean["vertex"], scale["vertex"] = c_mean[[0, 2]], np.array([iso, iso])
        mean["gravity"], scale["gravity"] = get("gravity_ee", UNITLESS_STD_FLOOR)
        angle3 = np.array([LENGTH_STD_FLOOR, LENGTH_STD_FLOOR, ANGLE_STD_FLOOR])
        mean["action"], scale["action"] = get("action_ee", angle3)
        mean["delta"], scale["delta"] = get("block_delta_ee", angle3)
        mean["tool_point"], scale["tool_point"] = get("tool_point_ee", LENGTH_STD_FLOOR)
        mean["tool_force"], scale["tool_force"] = get("tool_force_ee", FORCE_STD_FLOOR)
        mean["env_force"], scale["env_force"] = get("env_force_ee", FORCE_STD_FLOOR)
        scene = config.get("scene", {})
        for key, lo_hi in (("mass", _mass_range(scene)), ("mu", _mu_range(scene))):
            if lo_hi is None:
                vals = np.array([m["mu_ground" if key == "mu" else "mass"] for m in episodes_meta])
                lo_hi = (float(vals.min()), float(vals.max())) if len(vals) else (0.0, 1.0)
            lo, hi = lo_hi
            mean[key] = np.array([(lo + hi) / 2])
            scale[key] = np.array([max((hi - lo) / 2, UNITLESS_STD_FLOOR)])
        return cls(mean, scale)


def _mass_range(scene: dict[str, Any]) -> tuple[float, float] | None:
    return tuple(scene["mass"]) if "mass" in scene else None


def _mu_range(scene: dict[str, Any]) -> tuple[float, float] | None:
    if "friction_low" not in scene or "friction_span" not in scene:
        return None
    return scene["friction_low"], scene["friction_low"] + scene["friction_span"]


@dataclass
class WindowSet:
    """All steps of a set of episodes (flat, S steps) plus the window starts into them.

    Model inputs (normalized, float32): cloud (S, N, 3), vertices (S, V, 4), vertex_mask
    (S, V) bool, globals (S, 4) = mass, μ, gravity_ee (x, z); action (S, 3) = transition
    s → s+1 in the frame at s (zero at an episode's last step).
    Targets (normalized, float32): delta (S, 3) transition s → s+1, tool (S, 4) = tool
    point (2) and force (2) at s, env (S, V, 2) ground forces at s; all gripper frame.
    World (float64, SI): ee_pose, action_world, block_pose (S, 3), tool_point, tool_force
    (S, 2), env_force (S, V, 2), vertex_contact (S, V) force-label contact; per step:
    episode (S,) row into the per-episode arrays, mass, mu, gravity (S,).
    Per episode (E rows): vertices (E, V, 2) block frame, num_vertices, index, primitive,
    shape. starts (W,): window start steps; horizon: T.
    """

    horizon: int
    arrays: dict[str, np.ndarray]
    starts: np.ndarray
    episodes: dict[str, np.ndarray]
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.starts)

    @property
    def num_episodes(self) -> int:
        return len(self.episodes["index"])

    def window_steps(self, rows: np.ndarray | slice | None = None) -> np.ndarray:
        """Flat step indices (W, T+1) of the windows `rows` (all by default)."""
        starts = self.starts if rows is None else self.starts[rows]
        return starts[:, None] + np.arange(self.horizon + 1)[None, :]

    def primitive_of_windows(self) -> np.ndarray:
        """Primitive name of each window (W,)."""
        return self.episodes["primitive"][self.arrays["episode"][self.starts]]


def normalization_check(ws: WindowSet) -> list[str]:
    """Target components whose normalized std over the windows' steps is outside
    NORMALIZED_STD_BAND, as readable strings (empty when all are fine)."""
    steps = np.unique(ws.window_steps())
    if not len(steps):
        return []
    names = {"delta": ("Δx", "Δz", "Δθ"), "tool": ("tool px", "tool pz", "tool fx", "tool fz")}
    lo, hi = NORMALIZED_STD_BAND
    bad = []
    for key, labels in names.items():
        rows = steps if key == "tool" else ws.window_steps()[:, :-1].reshape(-1)
        std = ws.arrays[key][rows].std(0)
        bad += [
            f"{lab} {v:.3g}"
            for lab, v in zip(labels, std, strict=True)
            if v > CONSTANT_STD and not lo <= v <= hi
        ]
    return bad


MODEL_KEYS = ("cloud", "vertices", "vertex_mask", "globals", "action", "delta", "tool", "env")
CQP_KEYS = (
    "ee_pose",
    "action_world",
    "block_pose",
    "env_force",
    "vertex_contact",
    "mass",
    "mu",
    "gravity",
    "vertices_body",
)
"""World-frame per-step arrays the env-force loss through the CQP reads
(`cqp_arrays`; `learning.losses.env_cqp_loss`)."""
OBSERVATION_DIMS = {"cloud": 2, "vertices": 2, "vertex_mask": 1, "globals": 1}
"""The model's observation inputs, in the order its encoder takes them, with how many
trailing dimensions each has: cloud (N, 3), vertices (V, 4), vertex_mask (V,), globals (4,)."""
OBSERVATION_KEYS = tuple(OBSERVATION_DIMS)


def cqp_arrays(ws: WindowSet) -> dict[str, np.ndarray]:
    """The CQP_KEYS arrays of every step of `ws` (S rows; float64 SI, world frame):
    `WindowSet.arrays`' own, and vertices_body (S, V, 2), the block-frame polygon of each
    step's episode (zero-padded)."""
    out = {k: ws.arrays[k] for k in CQP_KEYS if k != "vertices_body"}
    out["vertices_body"] = ws.episodes["vertices"][ws.arrays["episode"]]
    return out


def split_episodes(
    indices: Sequence[int],
    val_fraction: float,
    test_fraction: float,
    seed: int | Sequence[int],
    classes: Sequence[str] | None = None,
) -> dict[str, list[int]]:
    """Deterministic split of episode indices into train/val/test by a seeded permutation.

    Each split with a nonzero fraction gets at least one episode when there are ≥ 3.
    A repeated index (one scripted episode from several simulators, in a mixed dataset) is
    one item: all its copies land in the same split. With `classes` (one label per index,
    e.g. "rectangle/push"), each class is split on its own (class k by the permutation of
    SeedSequence([seed, k]), classes in sorted order), so each split holds round(fraction ×
    class size) episodes of every class."""
    if classes is not None:
        label = dict(zip(np.asarray(list(indices), np.int64).tolist(), classes, strict=True))
        out: dict[str, list[int]] = {"test": [], "val": [], "train": []}
        for k, name in enumerate(sorted(set(label.values()))):
            members = [i for i, c in label.items() if c == name]
            part = split_episodes(members, val_fraction, test_fraction, [seed, k])
            for key in out:
                out[key] += part[key]
        return {key: sorted(v) for key, v in out.items()}
    idx = np.unique(np.asarray(list(indices), np.int64))
    n = len(idx)
    perm = idx[np.random.default_rng(seed).permutation(n)]

    def count(frac: float) -> int:
        k = round(frac * n)
        return max(k, 1) if frac > 0 and n >= 3 else k

    n_test, n_val = count(test_fraction), count(val_fraction)
    return {
        "test": sorted(perm[:n_test].tolist()),
        "val": sorted(perm[n_test : n_test + n_val].tolist()),
        "train": sorted(perm[n_test + n_val :].tolist()),
    }


def vertex_contact_from_pose(
    vertices_world: np.ndarray, valid: np.ndarray, contact_height: float
) -> np.ndarray:
    """Geometric ground contact: vertices (..., V, 2) world with z ≤ contact_height (m)."""
    return (vertices_world[..., 1] <= contact_height) & valid


def read_episodes(
    root: str | Path, max_episodes: int = 0, verify: bool = True
) -> tuple[Dataset, list]:
    """Open a dataset and read its ok episodes (the fields windows need); `verify`: the
    checks of `sims.store.Dataset` (checksums, shard set, finite labels)."""
    ds = Dataset(root, verify=verify)
    eps = []
    for ep in ds.episodes(STEP_FIELDS_READ):
        eps.append(ep)
        if max_episodes and len(eps) >= max_episodes:
            break
    if not eps:
        raise ValueError(f"dataset {root} has no ok episodes")
    return ds, eps


def usable_steps(steps: dict[str, np.ndarray], max_force: float) -> np.ndarray:
    """Steps (n,) that may be in a window: tool in contact and, if max_force > 0 (N), no
    tool or per-vertex ground force label above it (simulator failures)."""
    ok = steps["tool_in_contact"].astype(bool).copy()
    if max_force > 0:
        ok &= np.linalg.norm(steps["tool_force"], axis=-1) <= max_force
        ok &= (np.linalg.norm(steps["env_force"], axis=-1) <= max_force).all(-1)
    return ok


def window_starts(usable: np.ndarray, horizon: int) -> np.ndarray:
    """Steps t with usable[t..t+horizon] all true."""
    if len(usable) <= horizon:
        return np.zeros(0, np.int64)
    run = np.convolve(usable.astype(np.int64), np.ones(horizon + 1, np.int64), "valid")
    return np.flatnonzero(run == horizon + 1)


EE_STAT_FIELDS = (
    "block_pose_ee",
    "tool_point_ee",
    "tool_force_ee",
    "env_force_ee",
    "gravity_ee",
    "tool_cloud_ee",
    "block_delta_ee",
    "action_ee",
)
"""Gripper-frame fields (`sims.frames.ee_frame_labels`) the Normalizer is built from."""
STATS_FIELDS_READ = (
    "ee_pose",
    "action",
    "block_pose",
    "env_force",
    "tool_force",
    "tool_point",
    "tool_in_contact",
    "tool_cloud",
)
"""Schema fields `dataset_stats` reads."""


def _ee_stats(
    masked: Iterable[tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]],
) -> dict[str, dict]:
    """`sims.store.RunningStats` dicts of EE_STAT_FIELDS over each (steps, step mask (n,),
    transition mask (n−1,)): a step field over the masked steps, a transition field (block
    delta, action) over the masked transitions."""
    stats = {name: RunningStats() for name in EE_STAT_FIELDS}
    for steps, at_step, at_transition in masked:
        if not at_step.any():
            continue
        ee = ee_frame_labels(steps)
        for name in EE_STAT_FIELDS:
            arr = ee[name]
            stats[name].add(arr[at_transition if len(arr) < len(at_step) else at_step])
    return {k: v.to_dict() for k, v in stats.items()}


def dataset_stats(episodes: Iterable) -> dict[str, dict]:
    """Statistics of the gripper-frame fields over every in-contact step of `episodes` (a
    transition field: over the transitions from an in-contact step), for
    `Normalizer.from_stats`; `train.normalization = "dataset"` takes them over the whole
    dataset."""

    def in_contact(ep: Any) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        touch = ep.steps["tool_in_contact"].astype(bool)
        return ep.steps, touch, touch[:-1]

    return _ee_stats(in_contact(ep) for ep in episodes)


def window_stats(episodes: Iterable, horizon: int, max_force: float) -> dict[str, dict]:
    """Statistics of the gripper-frame fields over the steps (and transitions) that lie in
    windows of `horizon` transitions whose labels are under max_force N (0: no limit), for
    `Normalizer.from_stats`."""

    def in_windows(ep: Any) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        n = len(ep.steps["ee_pose"])
        step, transition = np.zeros(n, bool), np.zeros(max(n - 1, 0), bool)
        for t in window_starts(usable_steps(ep.steps, max_force), horizon):
            step[t : t + horizon + 1] = True
            transition[t : t + horizon] = True
        return ep.steps, step, transition

    return _ee_stats(in_windows(ep) for ep in episodes)


def episode_columns(
    ep: Any, row: int, norm: Normalizer, contact_height: float
) -> dict[str, np.ndarray]:
    """One episode's per-step WindowSet arrays (n rows each; keys as `WindowSet.arrays`):
    normalized model inputs and targets in the gripper frame, and the world-frame labels;
    `row` is the episode's row in the WindowSet's per-episode arrays."""
    m, st = ep.metadata, ep.steps
    n = len(st["ee_pose"])
    verts, valid = polygon(m)
    ee = ee_frame_labels(st)
    every_step = np.broadcast_to(verts, (n, MAX_VERTICES, 2))
    v_world = transform_points(st["block_pose"], every_step)
    v_ee = transform_points(ee["block_pose_ee"], every_step)
    geo = vertex_contact_from_pose(v_world, valid, contact_height)
    flags = np.broadcast_to(valid[:, None], (n, MAX_VERTICES, 1))
    vfeat = np.concatenate([norm.norm("vertex", v_ee), geo[..., None], flags], -1)
    vfeat[:, ~valid, :] = 0.0
    g = float(m.get("gravity", STANDARD_GRAVITY))
    glob = np.concatenate(
        [
            np.full((n, 1), norm.norm("mass", np.array([m["mass"]]))[0]),
            np.full((n, 1), norm.norm("mu", np.array([m["mu_ground"]]))[0]),
            norm.norm("gravity", ee["gravity_ee"] * g / STANDARD_GRAVITY),
        ],
        -1,
    )
    action, delta = np.zeros((n, 3)), np.zeros((n, 3))  # zero after the last step
    action[:-1] = norm.norm("action", ee["action_ee"])
    delta[:-1] = norm.norm("delta", ee["block_delta_ee"])
    env = norm.norm("env_force", ee["env_force_ee"])
    env[:, ~valid] = 0.0
    tool = [
        norm.norm("tool_point", ee["tool_point_ee"]),
        norm.norm("tool_force", ee["tool_force_ee"]),
    ]
    model_inputs_targets = {
        "cloud": norm.norm("cloud", ee["tool_cloud_ee"]),
        "vertices": vfeat,
        "vertex_mask": np.broadcast_to(valid, (n, MAX_VERTICES)).copy(),
        "globals": glob,
        "action": action,
        "delta": delta,
        "tool": np.concatenate(tool, -1),
        "env": env,
    }
    world = {
        "ee_pose": st["ee_pose"],
        "action_world": st["action"],
        "block_pose": st["block_pose"],
        "tool_point": st["tool_point"],
        "tool_force": st["tool_force"],
        "env_force": st["env_force"],
        "vertex_contact": st["vertex_contact"],
        "episode": np.full(n, row, np.int64),
        "mass": np.full(n, float(m["mass"])),
        "mu": np.full(n, float(m["mu_ground"])),
        "gravity": np.full(n, g),
    }
    as_float32 = {
        k: v if v.dtype == bool else v.astype(np.float32) for k, v in model_inputs_targets.items()
    }
    return {**as_float32, **world}


def polygon(metadata: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """An episode's block vertices (MAX_VERTICES, 2) in the block frame, zero-padded, and
    which rows are real (MAX_VERTICES,)."""
    nv = int(metadata["num_vertices"])
    verts = np.zeros((MAX_VERTICES, 2))
    verts[:nv] = np.asarray(metadata["vertices"], np.float64)
    return verts, np.arange(MAX_VERTICES) < nv


def build_windows(
    episodes: Iterable,
    horizon: int,
    norm: Normalizer,
    contact_height: float,
    max_force: float = 0.0,
) -> WindowSet:
    """Flatten episodes into a WindowSet (see its docstring) with T = horizon; windows
    need T+1 `usable_steps` in a row (tool in contact, labels under max_force N)."""
    cols: dict[str, list[np.ndarray]] = {}
    per_ep: dict[str, list] = {
        k: [] for k in ("vertices", "num_vertices", "index", "primitive", "shape")
    }
    starts: list[np.ndarray] = []
    offset, dropped = 0, 0
    for row, ep in enumerate(episodes):
        m, st = ep.metadata, ep.steps
        for k, v in episode_columns(ep, row, norm, contact_height).items():
            cols.setdefault(k, []).append(v)
        touch = st["tool_in_contact"].astype(bool)
        kept = window_starts(usable_steps(st, max_force), horizon)
        dropped += len(window_starts(touch, horizon)) - len(kept)
        starts.append(offset + kept)
        per_ep["vertices"].append(polygon(m)[0])
        per_ep["num_vertices"].append(int(m["num_vertices"]))
        per_ep["index"].append(int(m["index"]))
        per_ep["primitive"].append(str(m.get("primitive", "")))
        per_ep["shape"].append(str(m.get("shape", "")))
        offset += len(st["ee_pose"])
    if not cols:
        raise ValueError("no episodes to build windows from")
    arrays = {k: np.concatenate(v) for k, v in cols.items()}
    eps = {k: np.array(v) for k, v in per_ep.items()}
    s = np.concatenate(starts) if starts else np.zeros(0, np.int64)
    return WindowSet(
        horizon, arrays, s.astype(np.int64), eps, {"windows_dropped_max_force": int(dropped)}
    )


def load_splits(
    root: str | Path,
    config: TrainConfig,
    norm: Normalizer | None = None,
    which: Sequence[str] = SPLITS,
    verify: bool = True,
) -> tuple[dict[str, WindowSet], Normalizer, dict]:
    """Read the dataset at `root` (checked as `read_episodes` does), split its episodes and
    build a WindowSet per requested split, as `config` says: its horizon, contact_height,
    max_force, the split fields (val_fraction, test_fraction, split_seed, max_episodes) and,
    when `norm` is not given, its normalization (see `TrainConfig.normalization`).
    Returns (windows by split, normalizer, info) where info records the dataset root,
    digest, counts and each split's episodes."""
    horizon, max_force = config.horizon, config.max_force
    ds, eps = read_episodes(root, config.max_episodes, verify)
    split = split_episodes(
        [e.metadata["index"] for e in eps],
        config.val_fraction,
        config.test_fraction,
        config.split_seed,
        [f"{e.metadata['shape']}/{e.metadata['primitive']}" for e in eps]
        if config.stratify
        else None,
    )
    by_split = {
        name: [e for e in eps if e.metadata["index"] in set(split[name])] for name in SPLITS
    }
    metas = [e.metadata for e in eps]
    source = "checkpoint" if norm is not None else config.normalization
    if norm is None and config.normalization == "windows":
        stats = window_stats(by_split["train"], horizon, max_force)
    elif norm is None:  # every episode of the dataset, also beyond max_episodes
        everything = ds.episodes(STATS_FIELDS_READ) if config.max_episodes else eps
        stats = dataset_stats(everything)
    if norm is None:
        norm = Normalizer.from_stats(stats, ds.info.get("config", {}), metas)
    out = {}
    for name in which:
        chosen = eps if name == "all" else by_split[name]
        if chosen:
            out[name] = build_windows(chosen, horizon, norm, config.contact_height, max_force)
            out[name].meta["split"] = name
            out[name].meta["episodes"] = len(chosen)
    info = {
        "dataset": str(root),
        "config_digest": ds.info.get("config_digest", ""),
        "backend": ds.info.get("backend", ""),
        "episodes": len(eps),
        "split_episodes": split,
        "windows": {k: len(v) for k, v in out.items()},
        "windows_dropped_max_force": {
            k: v.meta["windows_dropped_max_force"] for k, v in out.items()
        },
        "normalization": source,
        "normalization_std": {k: norm.scale[k].tolist() for k in ("tool_force", "env_force")},
    }
    return out, norm, info
