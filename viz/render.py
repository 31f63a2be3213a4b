"""x–z animations of episodes with matplotlib (Agg): the block polygon, the table, the
gripper and the tool's nominal cube, the camera cloud, contact points, the tool force and
every ground force as arrows; with a prediction, the predicted block, tool force and CQP
ground forces drawn over the labels in their own colour.

Speed: the figure is built once; the static parts (axes, table, legend, titles) are drawn
once and kept as a background, and each frame restores it and draws only the moving
artists (blitting), whose data are set, not rebuilt. Several episodes (e.g. one per
backend) are panels of one figure sharing the view and the force scale, so they compare by
eye. Frames are RGB uint8 arrays; `write_frames` makes MP4 (imageio + imageio-ffmpeg, the
`viz` extra), GIF or PNG (Pillow, a matplotlib dependency).
"""

from __future__ import annotations

import io
import math
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sims.frames import transform_points
from sims.scene import MAX_VERTICES
from viz._deps import require
from viz.config import RenderConfig
from viz.episode import EpisodeView, VizError

FORMATS = (".mp4", ".gif", ".png")
"""Output files `drc render --out` writes, by suffix."""
DPI = 100
FORCE_ARROW_SHARE = 0.3
"""The largest force is drawn this share of the view's height (automatic force scale)."""
VIEW_MARGIN = 0.15
"""Share of the geometry's extent added around it."""
COLORS = {
    "block": "#9ecae1",
    "block_edge": "#3182bd",
    "table": "#e0e0e0",
    "table_edge": "#525252",
    "tool": "#969696",
    "gripper": "#252525",
    "cloud": "#31a354",
    "contact": "#de2d26",
    "tool_force": "#6a51a3",
    "env_force": "#e6550d",
    "pred": "#e7298a",
    "pred_env": "#f768a1",
}


def fps_of(views: Sequence[EpisodeView], cfg: RenderConfig) -> float:
    """Frames per second: `render.fps`, else one frame per control period (20 Hz default)."""
    if cfg.fps:
        return float(cfg.fps)
    return 1.0 / float(views[0].metadata.get("control_period", 0.05))


def _nice(x: float) -> float:
    """The largest 1-2-5 × 10^k value not above x (x > 0)."""
    k = math.floor(math.log10(x))
    for m in (5.0, 2.0, 1.0):
        if m * 10**k <= x:
            return m * 10**k
    return 10.0 ** (k - 1) * 5


class _Geometry:
    """Everything drawn for one view, precomputed for all steps (world x–z, m)."""

    def __init__(self, view: EpisodeView):
        m, st = view.metadata, view.steps
        n = view.num_steps
        nv = int(m["num_vertices"])
        verts = np.asarray(m["vertices"], float)[:nv]
        a = float(m.get("tool_size", 0.046))
        self.n = n
        self.block = transform_points(st["block_pose"], np.broadcast_to(verts, (n, nv, 2)))
        square = np.array([[-a / 2, 0.0], [a / 2, 0.0], [a / 2, -a], [-a / 2, -a]])
        self.tool = transform_points(st["ee_pose"], np.broadcast_to(square, (n, 4, 2)))
        grip = np.array([[-0.6 * a, 0.0], [0.6 * a, 0.0], [0.0, 0.0], [0.0, 0.5 * a]])
        self.gripper = transform_points(st["ee_pose"], np.broadcast_to(grip, (n, 4, 2)))
        self.cloud = np.asarray(st["tool_cloud"], float)[..., [0, 2]]
        self.contact = np.asarray(st["vertex_contact"], bool)[:, :nv]
        self.env_force = np.asarray(st["env_force"], float)[:, :nv]
        self.tool_point = np.asarray(st["tool_point"], float)
        self.tool_force = np.asarray(st["tool_force"], float)
        self.in_contact = np.asarray(st["tool_in_contact"], bool)
        self.time = np.asarray(st["time"], float)
        self.nv = nv
        self.pred = None
        p = view.prediction
        if p is not None:
            pose = np.where(p["valid"][:, None], p["block_pose"], 0.0)
            self.pred = {
                "valid": p["valid"],
                "block": transform_points(pose, np.broadcast_to(verts, (n, nv, 2))),
                "tool_point": p["tool_point"],
                "tool_force": p["tool_force"],
                "env_force": p["env_force"][:, :nv],
                "env_contact": p["env_contact"][:, :nv],
                "infeasible": p["infeasible"],
            }

    def extent(self) -> tuple[np.ndarray, np.ndarray]:
        pts = [self.block.reshape(-1, 2), self.tool.reshape(-1, 2), self.gripper.reshape(-1, 2)]
        if self.cloud.size:
            pts.append(self.cloud.reshape(-1, 2))
        allp = np.concatenate(pts)
        return allp.min(0), allp.max(0)

    def max_force(self) -> float:
        f = [np.linalg.norm(self.tool_force, axis=-1).max(initial=0.0)]
        f.append(np.linalg.norm(self.env_force, axis=-1).max(initial=0.0))
        if self.pred is not None and self.pred["valid"].any():
            v = self.pred["valid"]
            f.append(np.linalg.norm(self.pred["tool_force"][v], axis=-1).max(initial=0.0))
            f.append(np.linalg.norm(self.pred["env_force"][v], axis=-1).max(initial=0.0))
        return float(max(f))


QUIVER_STYLE = {
    "angles": "xy",
    "scale_units": "xy",
    "scale": 1.0,
    "headwidth": 3.5,
    "headlength": 4.5,
    "headaxislength": 4.0,
    "minlength": 0.0,
    "animated": True,
}
"""Force arrows: drawn in data units (m per N times the force scale), animated."""


class EpisodeAnimation:
    """A figure of one panel per view; `frame(i)` draws step i of every view (a view that
    ended earlier holds its last step) and returns it as an (H, W, 3) uint8 array."""

    def __init__(self, views: Sequence[EpisodeView], cfg: RenderConfig | None = None):
        if not views:
            raise VizError("nothing to render: no episodes")
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self.cfg = cfg = cfg or RenderConfig()
        self.views = list(views)
        self.geo = [_Geometry(v) for v in self.views]
        self.num_frames = max(g.n for g in self.geo)
        k = len(self.views)
        self.unit = min(cfg.width / 640, cfg.height / 400)
        self.fig = Figure(figsize=(k * cfg.width / DPI, cfg.height / DPI), dpi=DPI)
        self.canvas = FigureCanvasAgg(self.fig)
        self._limits()
        self._panels = [
            self._panel(i, v, g) for i, (v, g) in enumerate(zip(views, self.geo, strict=True))
        ]
        self._legend()
        self.canvas.draw()  # the static parts; moving artists are animated (not drawn here)
        self._background = self.canvas.copy_from_bbox(self.fig.bbox)

    # -- layout ----------------------------------------------------------------------------
    def _limits(self) -> None:
        """One view box for every panel (same metres per pixel) and one force scale."""
        cfg = self.cfg
        lo = np.min([g.extent()[0] for g in self.geo], 0)
        hi = np.max([g.extent()[1] for g in self.geo], 0)
        lo[1] = min(lo[1], 0.0)
        span = np.maximum(hi - lo, 0.02)
        lo, hi = lo - VIEW_MARGIN * span, hi + VIEW_MARGIN * span
        lo[1] = min(lo[1], -0.12 * (hi[1] - lo[1]))  # some table below z = 0
        two_rows = any(g.pred is not None for g in self.geo) and len(self.views) == 1
        top = 0.80 if two_rows else 0.85
        self._axes_box = (0.1, 0.17, 0.87, top - 0.17)  # panel fraction: left, bottom, w, h
        w_px = cfg.width * self._axes_box[2]
        h_px = cfg.height * self._axes_box[3]
        size = hi - lo
        per_px = max(size[0] / w_px, size[1] / h_px)  # m per pixel, equal on both axes
        centre = (lo + hi) / 2
        half = np.array([w_px, h_px]) * per_px / 2
        self.xlim = (centre[0] - half[0], centre[0] + half[0])
        self.zlim = (centre[1] - half[1], centre[1] + half[1])
        fmax = max(g.max_force() for g in self.geo)
        height = self.zlim[1] - self.zlim[0]
        if cfg.force_scale:
            self.force_scale = float(cfg.force_scale)
        else:
            self.force_scale = FORCE_ARROW_SHARE * height / fmax if fmax > 1e-9 else 0.01
        self.legend_force = _nice(0.15 * height / self.force_scale)

    def _axes(self, i: int, view: EpisodeView) -> Any:
        """Panel i's axes (x–z, metres), the table under z = 0 and the panel's title."""
        from matplotlib.patches import Rectangle

        k = len(self.views)
        u = self.unit
        left, bottom, w, h = self._axes_box
        ax = self.fig.add_axes(((i + left) / k, bottom, w / k, h))
        ax.set_xlim(*self.xlim)
        ax.set_ylim(*self.zlim)
        ax.set_aspect("equal", adjustable="box")
        ax.tick_params(labelsize=7 * u, length=2 * u, width=0.8 * u, pad=1)
        ax.set_xlabel("x (m)", fontsize=7 * u, labelpad=1)
        ax.set_ylabel("z (m)", fontsize=7 * u, labelpad=1)
        for side in ("top", "right"):
            ax.spines[side].set_visible(False)
        for side in ("left", "bottom"):
            ax.spines[side].set_linewidth(0.8 * u)
        x0, x1 = self.xlim
        z0 = self.zlim[0]
        ax.add_patch(Rectangle((x0, z0), x1 - x0, -z0, fc=COLORS["table"], ec="none", zorder=0))
        ax.axhline(0.0, color=COLORS["table_edge"], lw=1.2 * u, zorder=1)
        self.fig.text((i + 0.5) / k, 0.96, view.title, ha="center", va="center", fontsize=9 * u)
        return ax

    def _panel(self, i: int, view: EpisodeView, geo: _Geometry) -> dict[str, Any]:
        """Panel i's animated artists (block, tool, gripper, cloud, contacts, forces, clock)
        over its axes."""
        from matplotlib.lines import Line2D
        from matplotlib.patches import Polygon

        k = len(self.views)
        u = self.unit  # sizes (points) scale with the panel
        ax = self._axes(i, view)
        quiver = {**QUIVER_STYLE, "width": 0.005 / k**0.5}  # arrows in data units

        def polygon(xy: np.ndarray, **kw: Any) -> Any:
            return ax.add_patch(Polygon(xy, closed=True, animated=True, **kw))

        def line(**kw: Any) -> Any:
            return ax.add_line(Line2D([], [], animated=True, **kw))

        art: dict[str, Any] = {"ax": ax}
        art["block"] = polygon(
            geo.block[0],
            fc=COLORS["block"],
            ec=COLORS["block_edge"],
            lw=1.2 * u,
            alpha=0.8,
            zorder=2,
        )
        art["tool"] = polygon(
            geo.tool[0], fill=False, ec=COLORS["tool"], lw=0.8 * u, ls="--", zorder=3
        )
        art["gripper"] = line(color=COLORS["gripper"], lw=3 * u, solid_capstyle="butt", zorder=6)
        if self.cfg.cloud and geo.cloud.size:
            art["cloud"] = ax.scatter(
                geo.cloud[0, :, 0],
                geo.cloud[0, :, 1],
                s=2.0 * u * u,
                c=COLORS["cloud"],
                linewidths=0,
                zorder=4,
                animated=True,
            )
        art["contacts"] = line(
            ls="none", marker="o", ms=4 * u, mew=0, color=COLORS["contact"], zorder=7
        )
        art["tool_point"] = line(
            ls="none",
            marker="o",
            ms=3.5 * u,
            mew=u,
            mfc="white",
            color=COLORS["tool_force"],
            zorder=8,
        )
        zeros = np.zeros(MAX_VERTICES)
        art["env"] = ax.quiver(
            zeros, zeros, zeros, zeros, color=COLORS["env_force"], zorder=9, **quiver
        )
        art["tforce"] = ax.quiver(
            [0.0], [0.0], [0.0], [0.0], color=COLORS["tool_force"], zorder=10, **quiver
        )
        if geo.pred is not None:
            art["pred_block"] = polygon(
                geo.block[0], fill=False, ec=COLORS["pred"], lw=1.2 * u, ls="--", zorder=5
            )
            art["pred_env"] = ax.quiver(
                zeros, zeros, zeros, zeros, color=COLORS["pred_env"], zorder=9, **quiver
            )
            art["pred_tforce"] = ax.quiver(
                [0.0], [0.0], [0.0], [0.0], color=COLORS["pred"], zorder=10, **quiver
            )
        if i == 0:
            self._scale_arrow(ax, quiver)
        art["clock"] = self._clock(i, geo.pred is not None)
        return art

    def _clock(self, i: int, two_rows: bool) -> Any:
        """Panel i's time caption under its axes (lower with a second legend row)."""
        return self.fig.text(
            (i + 0.5) / len(self.views),
            0.055 if two_rows else 0.04,
            "",
            ha="center",
            va="center",
            fontsize=8 * self.unit,
            animated=True,
        )

    def _scale_arrow(self, ax: Any, quiver: dict[str, Any]) -> None:
        """The force scale: a reference arrow of a round force over the table."""
        (x0, x1), z0 = self.xlim, self.zlim[0]
        f, s = self.legend_force, self.force_scale
        xa, za = x0 + 0.03 * (x1 - x0), z0 + 0.5 * (0.0 - z0)
        ax.quiver([xa], [za], [f * s], [0.0], color="#525252", **{**quiver, "animated": False})
        ax.text(xa + f * s, za, f"  {f:g} N", fontsize=7 * self.unit, va="center")

    def _legend(self) -> None:
        """One legend row (two with predictions) across the top of the figure."""
        from matplotlib.lines import Line2D

        u = self.unit
        handles = [
            Line2D([], [], color=COLORS["block_edge"], lw=2 * u, label="block"),
            Line2D([], [], color=COLORS["tool"], lw=u, ls="--", label="tool (undeformed)"),
            Line2D([], [], color=COLORS["gripper"], lw=2.5 * u, label="gripper"),
            Line2D(
                [], [], color=COLORS["cloud"], ls="none", marker="o", ms=2 * u, label="camera cloud"
            ),
            Line2D(
                [], [], color=COLORS["contact"], ls="none", marker="o", ms=3 * u, label="contact"
            ),
            Line2D([], [], color=COLORS["tool_force"], lw=2 * u, label="tool force"),
            Line2D([], [], color=COLORS["env_force"], lw=2 * u, label="ground forces"),
        ]
        if any(g.pred is not None for g in self.geo):
            handles += [
                Line2D([], [], color=COLORS["pred"], lw=1.2 * u, ls="--", label="model: block"),
                Line2D([], [], color=COLORS["pred"], lw=2 * u, label="model: tool force"),
                Line2D([], [], color=COLORS["pred_env"], lw=2 * u, label="CQP: ground forces"),
            ]
        rows = math.ceil(len(handles) / (7 * len(self.views)))
        per_row = math.ceil(len(handles) / rows)
        self.fig.legend(
            handles=handles,
            loc="upper center",
            bbox_to_anchor=(0.5, 0.925),
            ncol=per_row,
            fontsize=6.5 * u,
            frameon=False,
            handlelength=1.6,
            columnspacing=1.2,
            borderaxespad=0.0,
        )

    # -- frames ----------------------------------------------------------------------------
    def _update(self, art: dict[str, Any], geo: _Geometry, i: int) -> None:
        t = min(i, geo.n - 1)
        s = self.force_scale
        art["block"].set_xy(geo.block[t])
        art["tool"].set_xy(geo.tool[t])
        g = geo.gripper[t]
        art["gripper"].set_data(g[[0, 1, 2, 3], 0], g[[0, 1, 2, 3], 1])
        if "cloud" in art:
            art["cloud"].set_offsets(geo.cloud[t])
        c = geo.contact[t]
        art["contacts"].set_data(geo.block[t][c, 0], geo.block[t][c, 1])
        env_xy = np.zeros((MAX_VERTICES, 2))
        env_xy[: geo.nv] = geo.block[t]
        env = np.zeros((MAX_VERTICES, 2))
        env[: geo.nv] = geo.env_force[t] * s
        art["env"].set_offsets(env_xy)
        art["env"].set_UVC(*_masked(env, np.linalg.norm(env, axis=1) > 0))
        touching = bool(geo.in_contact[t])
        tp = geo.tool_point[t]
        art["tool_point"].set_data([tp[0]] if touching else [], [tp[1]] if touching else [])
        art["tforce"].set_offsets(tp[None])
        art["tforce"].set_UVC(*_masked(geo.tool_force[t][None] * s, np.array([touching])))
        tf = np.linalg.norm(geo.tool_force[t]) if touching else 0.0
        text = (
            f"t = {geo.time[t] - geo.time[0]:.2f} s   step {t}/{geo.n - 1}   "
            f"tool {tf:.2f} N   ground {np.linalg.norm(geo.env_force[t].sum(0)):.2f} N"
        )
        p = geo.pred
        if p is not None:
            ok = bool(p["valid"][t])
            art["pred_block"].set_xy(p["block"][t])
            art["pred_block"].set_visible(ok)
            penv = np.zeros((MAX_VERTICES, 2))
            if ok:
                penv[: geo.nv] = p["env_force"][t] * s
            pxy = np.zeros((MAX_VERTICES, 2))
            pxy[: geo.nv] = p["block"][t]
            art["pred_env"].set_offsets(pxy)
            art["pred_env"].set_UVC(*_masked(penv, np.linalg.norm(penv, axis=1) > 0))
            ptp = np.nan_to_num(p["tool_point"][t])
            art["pred_tforce"].set_offsets(ptp[None])
            pf = np.nan_to_num(p["tool_force"][t])[None] * s
            art["pred_tforce"].set_UVC(*_masked(pf, np.array([ok])))
            if ok:
                dpos = np.linalg.norm(p["block"][t].mean(0) - geo.block[t].mean(0)) * 1e3
                df = np.linalg.norm(p["tool_force"][t] - geo.tool_force[t])
                text += f"\nmodel: block {dpos:.1f} mm off, tool force {df:.2f} N off"
                if p["infeasible"][t]:
                    text += " (CQP infeasible)"
        if i >= geo.n:
            text += "   (ended)"
        art["clock"].set_text(text)

    def frame(self, i: int) -> np.ndarray:
        """Step i of every panel as an (H, W, 3) uint8 RGB array."""
        self.canvas.restore_region(self._background)
        for art, geo in zip(self._panels, self.geo, strict=True):
            self._update(art, geo, i)
            ax = art["ax"]
            for key, a in art.items():
                if key in ("ax", "clock"):
                    continue
                ax.draw_artist(a)
            self.fig.draw_artist(art["clock"])
        return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()

    def frames(self) -> Iterator[np.ndarray]:
        for i in range(self.num_frames):
            yield self.frame(i)

    def close(self) -> None:
        self.fig.clear()


def _masked(uv: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Quiver U, V with the arrows not kept masked out (not drawn)."""
    mask = ~np.asarray(keep, bool)
    return np.ma.masked_array(uv[:, 0], mask), np.ma.masked_array(uv[:, 1], mask)


def check_output(path: str | Path, overwrite: bool) -> Path:
    """The output file, refused before any work: an unknown suffix (naming the allowed
    ones), an existing file without `overwrite`, a missing or unwritable directory."""
    import os

    path = Path(path)
    if path.suffix.lower() not in FORMATS:
        raise VizError(
            f"--out {path}: unknown format {path.suffix or '(no suffix)'!r}; allowed: "
            f"{', '.join(FORMATS)}"
        )
    if path.is_dir():
        raise VizError(f"--out {path} is a directory; name a file ({', '.join(FORMATS)})")
    if path.exists() and not overwrite:
        raise VizError(f"--out {path} exists; pass --overwrite to replace it")
    parent = path.parent
    if not parent.is_dir():
        raise VizError(f"--out {path}: {parent} is not an existing directory")
    if not os.access(parent, os.W_OK):
        raise VizError(f"--out {path}: no permission to write in {parent}")
    return path


def write_frames(
    frames: Iterator[np.ndarray], path: str | Path, fps: float, quality: int = 8
) -> int:
    """Write RGB frames to `path` (.mp4: imageio-ffmpeg; .gif: Pillow; .png: the first frame
    only). GIF and PNG are encoded in memory and written by `sims.diskio.write_bytes`; the
    MP4 goes through a temporary file that is checked to be a whole MP4 before its rename
    (ffmpeg reports a full disk only on its stderr). Either way a failed write raises
    WriteFailed naming the file and leaves nothing under its name. Returns the frames
    written."""
    import os

    from sims.diskio import write_bytes

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in (".gif", ".png"):
        buf = io.BytesIO()
        if suffix == ".gif":
            count = _write_gif(frames, buf, fps)
        else:
            from PIL import Image

            Image.fromarray(next(iter(frames))).save(buf, format="PNG", optimize=True)
            count = 1
        write_bytes(path, buf.getvalue())
        return count
    if suffix != ".mp4":
        raise VizError(f"unknown format {suffix!r}; allowed: {', '.join(FORMATS)}")
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{suffix}")
    try:
        count = _write_mp4(frames, tmp, fps, quality)
        _check_mp4(tmp, path)
        os.replace(tmp, path)
    except OSError as err:
        from sims.diskio import write_failed

        raise write_failed(path, None, err) from None
    finally:
        tmp.unlink(missing_ok=True)
    return count


MP4_BOXES = (b"ftyp", b"moov", b"mdat")
"""Top-level boxes every MP4 that ffmpeg finishes holds."""


def _check_mp4(tmp: Path, path: Path) -> None:
    """Refuse an MP4 whose top-level boxes do not tile the file exactly or lack one of
    MP4_BOXES: ffmpeg could not finish it (a full disk), though it exits normally."""
    from sims.diskio import WriteFailed, free_space_note, human_bytes

    size, seen, at = tmp.stat().st_size, set(), 0
    with open(tmp, "rb") as f:
        while at + 8 <= size:
            f.seek(at)
            head = f.read(16)
            box, kind = int.from_bytes(head[:4], "big"), head[4:8]
            if box == 1 and len(head) == 16:
                box = int.from_bytes(head[8:16], "big")
            if box < 8:
                break
            seen.add(kind)
            at += box
    if at != size or not set(MP4_BOXES) <= seen:
        left = free_space_note(path, " with ")
        raise WriteFailed(
            f"cannot write {path}: ffmpeg could not finish the MP4 (it stopped after "
            f"{human_bytes(size)}{left}; is the file system full?): free space (or choose "
            "another --out) and run the same command again; nothing partial kept"
        )


def _write_mp4(frames: Iterator[np.ndarray], path: Path, fps: float, quality: int) -> int:
    iio = require("imageio.v2", "MP4 output")
    require("imageio_ffmpeg", "MP4 output")
    count = 0
    writer = iio.get_writer(
        str(path),
        format="FFMPEG",
        mode="I",
        fps=fps,
        codec="libx264",
        quality=quality,
        pixelformat="yuv420p",
        macro_block_size=16,
        ffmpeg_log_level="fatal",  # a failed write is found by _check_mp4 and said once
        output_params=["-preset", "veryfast"],
    )
    try:
        for f in frames:
            writer.append_data(f)
            count += 1
    finally:
        writer.close()
    return count


def _write_gif(frames: Iterator[np.ndarray], path: Path | io.BytesIO, fps: float) -> int:
    from PIL import Image

    images = [
        Image.fromarray(f).quantize(colors=128, method=Image.Quantize.FASTOCTREE) for f in frames
    ]  # a palette per frame; octree: 5x faster than median cut, ~1 level mean error
    if not images:
        raise VizError("no frames to write")
    images[0].save(
        path,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=round(1000.0 / fps),
        loop=0,
        disposal=1,
    )
    return len(images)


def render(
    views: Sequence[EpisodeView],
    out: str | Path,
    cfg: RenderConfig | None = None,
    step: int | None = None,
) -> dict[str, Any]:
    """Animate `views` side by side into `out` (.mp4, .gif; .png: one still of `step`,
    default the middle step). Returns {"path", "frames", "fps", "size", "force_scale_m_per_n"}.
    The output path is checked by the caller (`check_output`)."""
    cfg = cfg or RenderConfig()
    path = Path(out)
    if path.suffix.lower() == ".mp4" and (cfg.width % 16 or cfg.height % 16):
        raise VizError(
            f"MP4 frames must be multiples of 16 px: render.width = {cfg.width}, "
            f"render.height = {cfg.height}"
        )
    anim = EpisodeAnimation(views, cfg)
    fps = fps_of(views, cfg)
    try:
        if path.suffix.lower() == ".png":
            i = anim.num_frames // 2 if step is None else step
            if not 0 <= i < anim.num_frames:
                raise VizError(f"--step {i} is out of range: 0–{anim.num_frames - 1}")
            count = write_frames(iter([anim.frame(i)]), path, fps)
        else:
            count = write_frames(anim.frames(), path, fps, cfg.quality)
    finally:
        anim.close()
    return {
        "path": str(path),
        "frames": count,
        "fps": fps,
        "size": [len(views) * cfg.width, cfg.height],
        "force_scale_m_per_n": anim.force_scale,
    }
