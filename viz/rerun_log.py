"""Episodes as a Rerun recording (.rrd, `rerun-sdk` from the `viz` extra): a 3D, scrubbable
view of the block prism, the gripper and the tool's nominal cube, the camera cloud, contact
points and the forces over time, with plots of the force magnitudes.

Entities (world frame, z up, metres; `<v>` is each episode's label, e.g. its backend):
    world/table                      static box under z = 0
    world/<v>                        static offset along y that sets episodes side by side
    world/<v>/block                  pose per step (Transform3D: rotation about −y by θ)
    world/<v>/block/prism            static mesh of the extruded polygon (block frame)
    world/<v>/gripper                pose per step; gripper/tool: the undeformed tool cube
    world/<v>/tool_cloud             camera cloud per step (Points3D)
    world/<v>/contacts               polygon vertices carrying ground force (Points3D)
    world/<v>/forces/tool            tool force at the tool point (Arrows3D)
    world/<v>/forces/ground          ground force per vertex (Arrows3D)
    world/<v>/model/...              with a prediction: block, forces/tool, forces/ground
    plots/<v>/...                    |tool force|, |Σ ground force| (and the model's), N
Timelines: `step` (control step) and `time` (s from the first step). Arrows are drawn at
`force_scale` m per N (the recording's `README` entity says which).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sims.diskio import write_bytes
from viz._deps import require
from viz.config import RenderConfig
from viz.episode import EpisodeView, VizError

APPLICATION_ID = "drc"
VIEW_SPACING = 2.5
"""Episodes are this many block depths apart along y."""
RGB = {
    "block": (158, 202, 225),
    "tool": (150, 150, 150),
    "gripper": (37, 37, 37),
    "cloud": (49, 163, 84),
    "contact": (222, 45, 38),
    "tool_force": (106, 81, 163),
    "env_force": (230, 85, 13),
    "pred": (231, 41, 138),
    "pred_env": (247, 104, 161),
}


def prism_mesh(vertices: np.ndarray, depth: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (2V, 3) and triangles of a polygon (V, 2) in x–z extruded over y ∈ ±depth/2."""
    v = len(vertices)
    front = np.stack([vertices[:, 0], np.full(v, -depth / 2), vertices[:, 1]], -1)
    back = front + np.array([0.0, depth, 0.0])
    tris = [[0, i + 1, i] for i in range(1, v - 1)]  # caps (fans)
    tris += [[v, v + i, v + i + 1] for i in range(1, v - 1)]
    for i in range(v):
        j = (i + 1) % v
        tris += [[i, j, j + v], [i, j + v, i + v]]
    return np.vstack([front, back]), np.asarray(tris, np.uint32)


def _xyz(xz: np.ndarray) -> np.ndarray:
    """x–z points (..., 2) at y = 0 as (..., 3)."""
    xz = np.asarray(xz, float)
    return np.stack([xz[..., 0], np.zeros(xz.shape[:-1]), xz[..., 1]], -1)


def _pose_transform(rr: Any, pose: np.ndarray) -> Any:
    """A planar pose (x, z, θ) as a Rerun transform (θ counter-clockwise in x–z = about −y)."""
    return rr.Transform3D(
        translation=[float(pose[0]), 0.0, float(pose[1])],
        rotation=rr.RotationAxisAngle(axis=[0.0, -1.0, 0.0], radians=float(pose[2])),
    )


def _labels(views: Sequence[EpisodeView]) -> list[str]:
    out: list[str] = []
    for v in views:
        base = "".join(c if c.isalnum() or c in "_-" else "_" for c in v.label) or "episode"
        name, k = base, 1
        while name in out:
            k += 1
            name = f"{base}_{k}"
        out.append(name)
    return out


def force_scale_for(views: Sequence[EpisodeView], cfg: RenderConfig) -> float:
    """m per N: `render.force_scale`, else the largest force drawn 0.3 × the scene height."""
    if cfg.force_scale:
        return float(cfg.force_scale)
    from viz.render import FORCE_ARROW_SHARE, _Geometry

    geo = [_Geometry(v) for v in views]
    fmax = max(g.max_force() for g in geo)
    height = max(float(g.extent()[1][1]) for g in geo)
    return FORCE_ARROW_SHARE * max(height, 0.05) / fmax if fmax > 1e-9 else 0.01


def check_rrd_output(path: str | Path, overwrite: bool) -> Path:
    """The .rrd file, refused before any work when it exists (without `overwrite`), has
    another suffix or its directory is missing or unwritable."""
    path = Path(path)
    if path.suffix.lower() != ".rrd":
        raise VizError(f"--rerun {path}: a Rerun recording ends in .rrd")
    if path.is_dir():
        raise VizError(f"--rerun {path} is a directory; name a .rrd file")
    if path.exists() and not overwrite:
        raise VizError(f"--rerun {path} exists; pass --overwrite to replace it")
    if not path.parent.is_dir():
        raise VizError(f"--rerun {path}: {path.parent} is not an existing directory")
    if not os.access(path.parent, os.W_OK):
        raise VizError(f"--rerun {path}: no permission to write in {path.parent}")
    return path


def write_rerun(
    views: Sequence[EpisodeView], path: str | Path, cfg: RenderConfig | None = None
) -> dict[str, Any]:
    """Write `views` as one Rerun recording at `path` (built in memory, then written through
    a temporary file renamed into place: a full disk raises WriteFailed naming the bytes).
    Returns {"path", "entities", "steps", "force_scale_m_per_n"}."""
    rr = require("rerun", "Rerun output (--rerun)")
    cfg = cfg or RenderConfig()
    path = Path(path)
    scale = force_scale_for(views, cfg)
    labels = _labels(views)
    rec = rr.RecordingStream(APPLICATION_ID)
    memory = rec.memory_recording()  # the disk is written once, whole (sims.diskio)
    _log_static(rr, rec, views, labels, scale)
    for view, label in zip(views, labels, strict=True):
        _log_episode(rr, rec, view, label, scale, cfg)
    rec.flush()
    data = memory.drain_as_bytes()
    rec.disconnect()
    write_bytes(path, data)
    return {
        "path": str(path),
        "entities": [f"world/{lb}" for lb in labels],
        "steps": max(v.num_steps for v in views),
        "force_scale_m_per_n": scale,
    }


def _log_static(
    rr: Any, rec: Any, views: Sequence[EpisodeView], labels: list[str], scale: float
) -> None:
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    depth = max(float(v.metadata.get("depth", 0.09)) for v in views)
    xs = np.concatenate(
        [v.steps["block_pose"][:, 0] for v in views] + [v.steps["ee_pose"][:, 0] for v in views]
    )
    span_y = depth * VIEW_SPACING * (len(views) - 1) + 2 * depth
    rec.log(
        "world/table",
        rr.Boxes3D(
            centers=[[float(xs.mean()), depth * VIEW_SPACING * (len(views) - 1) / 2, -0.0025]],
            half_sizes=[[float(np.ptp(xs)) / 2 + 0.15, span_y / 2, 0.0025]],
            colors=[(210, 210, 210)],
            fill_mode="solid",
        ),
        static=True,
    )
    lines = [
        "# drc episodes",
        "",
        f"Arrows: {scale:.4g} m per N (tool force purple, ground forces orange; the model's "
        "and the CQP's in pink). World frame: x along the table, z up, metres.",
        "",
    ]
    for view, label in zip(views, labels, strict=True):
        m = view.metadata
        lines.append(
            f"- `world/{label}`: {view.title}; {view.num_steps} steps; mass {m.get('mass', 0):.3f}"
            f" kg, μ ground {m.get('mu_ground', 0):.3f}"
        )
    rec.log("README", rr.TextDocument("\n".join(lines), media_type="text/markdown"), static=True)
    for i, (view, label) in enumerate(zip(views, labels, strict=True)):
        m = view.metadata
        root = f"world/{label}"
        rec.log(root, rr.Transform3D(translation=[0.0, i * depth * VIEW_SPACING, 0.0]), static=True)
        nv = int(m["num_vertices"])
        verts = np.asarray(m["vertices"], float)[:nv]
        pos, tris = prism_mesh(verts, float(m.get("depth", 0.09)))
        rec.log(
            f"{root}/block/prism",
            rr.Mesh3D(
                vertex_positions=pos,
                triangle_indices=tris,
                vertex_colors=np.tile(RGB["block"], (len(pos), 1)).astype(np.uint8),
            ),
            static=True,
        )
        a = float(m.get("tool_size", 0.046))
        rec.log(
            f"{root}/gripper/tool",
            rr.Boxes3D(
                centers=[[0.0, 0.0, -a / 2]],
                half_sizes=[[a / 2, a / 2, a / 2]],
                colors=[RGB["tool"]],
                fill_mode="majorwireframe",
            ),
            static=True,
        )
        rec.log(
            f"{root}/gripper/plate",
            rr.Boxes3D(
                centers=[[0.0, 0.0, 0.003]],
                half_sizes=[[0.6 * a, 0.6 * a, 0.003]],
                colors=[RGB["gripper"]],
                fill_mode="solid",
            ),
            static=True,
        )


def _arrows(rr: Any, origins: np.ndarray, vectors: np.ndarray, color: tuple[int, ...]) -> Any:
    return rr.Arrows3D(
        origins=_xyz(origins).reshape(-1, 3),
        vectors=_xyz(vectors).reshape(-1, 3),
        colors=[color] * len(origins),
        radii=0.001,
    )


def _outline(rr: Any, world: np.ndarray, m: dict[str, Any]) -> Any:
    """The prism's two faces (y = ±depth/2) as closed line strips, from x–z vertices."""
    half = float(m.get("depth", 0.09)) / 2
    strips = []
    if len(world):
        ring = _xyz(np.vstack([world, world[:1]]))
        strips = [ring - np.array([0.0, half, 0.0]), ring + np.array([0.0, half, 0.0])]
    return rr.LineStrips3D(strips, colors=[RGB["pred"]] * len(strips), radii=0.0008)


def _log_episode(
    rr: Any, rec: Any, view: EpisodeView, label: str, scale: float, cfg: RenderConfig
) -> None:
    m, st = view.metadata, view.steps
    from sims.frames import transform_points

    root = f"world/{label}"
    nv = int(m["num_vertices"])
    verts = np.asarray(m["vertices"], float)[:nv]
    t0 = float(st["time"][0])
    pred = view.prediction
    for t in range(view.num_steps):
        rec.set_time("step", sequence=t)
        rec.set_time("time", duration=float(st["time"][t]) - t0)
        rec.log(f"{root}/block", _pose_transform(rr, st["block_pose"][t]))
        rec.log(f"{root}/gripper", _pose_transform(rr, st["ee_pose"][t]))
        if cfg.cloud:
            rec.log(
                f"{root}/tool_cloud",
                rr.Points3D(np.asarray(st["tool_cloud"][t]), colors=[RGB["cloud"]], radii=0.0006),
            )
        world = transform_points(st["block_pose"][t], verts)
        contact = np.asarray(st["vertex_contact"][t, :nv], bool)
        rec.log(
            f"{root}/contacts",
            rr.Points3D(_xyz(world[contact]).reshape(-1, 3), colors=[RGB["contact"]], radii=0.002),
        )
        env = np.asarray(st["env_force"][t, :nv])
        has = np.linalg.norm(env, axis=1) > 0
        rec.log(
            f"{root}/forces/ground", _arrows(rr, world[has], env[has] * scale, RGB["env_force"])
        )
        touching = bool(st["tool_in_contact"][t])
        tp, tf = st["tool_point"][t][None], st["tool_force"][t][None]
        keep = slice(0, 1 if touching else 0)
        rec.log(f"{root}/forces/tool", _arrows(rr, tp[keep], tf[keep] * scale, RGB["tool_force"]))
        rec.log(f"plots/{label}/tool_force", rr.Scalars(float(np.linalg.norm(tf)) * touching))
        rec.log(f"plots/{label}/ground_force", rr.Scalars(float(np.linalg.norm(env.sum(0)))))
        if pred is None:
            continue
        ok = bool(pred["valid"][t])
        pose = pred["block_pose"][t] if ok else st["block_pose"][t]
        pworld = transform_points(pose, verts)
        rec.log(f"{root}/model/block", _outline(rr, pworld if ok else pworld[:0], m))
        penv = np.nan_to_num(pred["env_force"][t, :nv]) if ok else np.zeros((nv, 2))
        phas = np.linalg.norm(penv, axis=1) > 0
        rec.log(
            f"{root}/model/forces/ground",
            _arrows(rr, pworld[phas], penv[phas] * scale, RGB["pred_env"]),
        )
        n = 1 if ok else 0
        rec.log(
            f"{root}/model/forces/tool",
            _arrows(
                rr,
                np.nan_to_num(pred["tool_point"][t][None])[:n],
                np.nan_to_num(pred["tool_force"][t][None])[:n] * scale,
                RGB["pred"],
            ),
        )
        if ok:
            rec.log(
                f"plots/{label}/model_tool_force",
                rr.Scalars(float(np.linalg.norm(pred["tool_force"][t]))),
            )
            rec.log(
                f"plots/{label}/cqp_ground_force",
                rr.Scalars(float(np.linalg.norm(penv.sum(0)))),
            )
