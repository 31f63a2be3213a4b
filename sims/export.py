"""Export a stored dataset to other tools' formats: LeRobot v3 (`drc export --format lerobot`).

Reads a dataset through `sims.store.Dataset` only (no simulator, no torch) and writes with
pyarrow (the `viz` extra). The LeRobot v3.0 layout (`LeRobotDataset`, lerobot >= 0.4):

    DIR/meta/info.json                          codebase_version "v3.0", fps, features, paths
    DIR/meta/stats.json                         per feature: min, max, mean, std, count, q01..q99
    DIR/meta/tasks.parquet                      task (pandas index), task_index
    DIR/meta/episodes/chunk-000/file-000.parquet  one row per episode: length, frame range,
                                                data file, per-episode stats, drc metadata
    DIR/data/chunk-000/file-000.parquet         one row per step, many episodes per file

Every step field of the drc schema is a fixed-shape feature, copied exactly (same dtype):
ee_pose → `observation.state`, block_pose → `observation.environment_state`, tool_cloud →
`observation.tool_cloud` (padded with zeros to `cloud_points` rows; `observation.
tool_cloud_mask` marks the real ones), action → `action`, and time, vertex_contact,
env_force, tool_force, tool_point, tool_wrench, tool_in_contact, balance_residual under
their own names; `block_vertices` (5, 2) and `vertex_mask` (5,) repeat the episode's polygon
on every step. LeRobot's own columns: timestamp (float32, frame_index / fps), frame_index,
episode_index (0..E-1 over the ok episodes, in order), index (global frame), task_index
(the task "<primitive> the <shape>"). The drc episode number and the whole episode
metadata are columns of the episodes table (`drc/index`, `drc/metadata` as JSON, ...);
`info.json["drc"]` names the source dataset and the field map. fps = 1 / control_period,
which LeRobot stores as an integer. Statistics: per episode exact (numpy quantiles); the
dataset's as LeRobot aggregates them (exact min, max, mean, std and count; quantiles the
frame-weighted mean of the episodes').
"""

from __future__ import annotations

import importlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from sims.diskio import WriteFailed, free_space_note, human_bytes
from sims.scene import MAX_VERTICES
from sims.store import Dataset, Episode

FORMATS = ("lerobot",)
"""Formats `drc export --format` writes."""
CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
"""Files per chunk directory (LeRobot's default)."""
DATA_FILES_SIZE_MB = 100
"""A data or episodes file is closed once it holds about this much (LeRobot's default)."""
VIDEO_FILES_SIZE_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
ROBOT_TYPE = "drc_soft_tool_planar"
INDEX_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")

FIELD_MAP = {
    "ee_pose": "observation.state",
    "block_pose": "observation.environment_state",
    "tool_cloud": "observation.tool_cloud",
    "action": "action",
    "time": "time",
    "vertex_contact": "vertex_contact",
    "env_force": "env_force",
    "tool_force": "tool_force",
    "tool_point": "tool_point",
    "tool_wrench": "tool_wrench",
    "tool_in_contact": "tool_in_contact",
    "balance_residual": "balance_residual",
}
"""drc step field → LeRobot feature (the copy is exact)."""


class ExportError(ValueError):
    """An export that cannot be made as asked; the message says why."""


def _pyarrow() -> tuple[Any, Any]:
    try:
        return importlib.import_module("pyarrow"), importlib.import_module("pyarrow.parquet")
    except ImportError as err:
        raise ImportError(f"export needs pyarrow: pip install 'drc[viz]' ({err})") from err


def lerobot_features(cloud_points: int) -> dict[str, dict[str, Any]]:
    """The `features` of info.json: dtype, shape and names of every per-step column."""
    v = [f"v{i}" for i in range(MAX_VERTICES)]
    pose = ["x", "z", "theta"]
    return {
        "observation.state": {"dtype": "float64", "shape": [3], "names": pose},
        "observation.environment_state": {"dtype": "float64", "shape": [3], "names": pose},
        "observation.tool_cloud": {
            "dtype": "float32",
            "shape": [cloud_points, 3],
            "names": ["point", "xyz"],
        },
        "observation.tool_cloud_mask": {
            "dtype": "bool",
            "shape": [cloud_points],
            "names": ["point"],
        },
        "action": {"dtype": "float64", "shape": [3], "names": ["dx", "dz", "dtheta"]},
        "time": {"dtype": "float64", "shape": [1], "names": None},
        "vertex_contact": {"dtype": "bool", "shape": [MAX_VERTICES], "names": v},
        "vertex_mask": {"dtype": "bool", "shape": [MAX_VERTICES], "names": v},
        "block_vertices": {
            "dtype": "float64",
            "shape": [MAX_VERTICES, 2],
            "names": ["vertex", "xz"],
        },
        "env_force": {"dtype": "float64", "shape": [MAX_VERTICES, 2], "names": ["vertex", "xz"]},
        "tool_force": {"dtype": "float64", "shape": [2], "names": ["fx", "fz"]},
        "tool_point": {"dtype": "float64", "shape": [2], "names": ["x", "z"]},
        "tool_wrench": {"dtype": "float64", "shape": [3], "names": ["fx", "fz", "tau"]},
        "tool_in_contact": {"dtype": "bool", "shape": [1], "names": None},
        "balance_residual": {"dtype": "float64", "shape": [3], "names": ["fx", "fz", "tau"]},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }


def episode_task(metadata: dict[str, Any]) -> str:
    """The LeRobot task of an episode: "<primitive> the <shape>"."""
    return f"{metadata.get('primitive', 'move')} the {metadata.get('shape', 'block')}"


def frame_columns(
    ep: Episode, cloud_points: int, episode_index: int, first_index: int, task_index: int, fps: int
) -> dict[str, np.ndarray]:
    """One episode's rows: feature name → array (T+1, *shape) of the feature's dtype."""
    st, m = ep.steps, ep.metadata
    n = len(st["time"])
    cloud = np.asarray(st["tool_cloud"])
    points = cloud.shape[1]
    padded = np.zeros((n, cloud_points, 3), np.float32)
    padded[:, :points] = cloud
    mask = np.zeros((n, cloud_points), bool)
    mask[:, :points] = True
    nv = int(m["num_vertices"])
    verts = np.zeros((MAX_VERTICES, 2))
    verts[:nv] = np.asarray(m["vertices"], np.float64)
    cols = {FIELD_MAP[k]: np.asarray(st[k]) for k in FIELD_MAP if k != "tool_cloud"}
    cols["observation.tool_cloud"] = padded
    cols["observation.tool_cloud_mask"] = mask
    cols["vertex_mask"] = np.broadcast_to(np.arange(MAX_VERTICES) < nv, (n, MAX_VERTICES)).copy()
    cols["block_vertices"] = np.broadcast_to(verts, (n, MAX_VERTICES, 2)).copy()
    frame = np.arange(n, dtype=np.int64)
    cols["timestamp"] = (frame / fps).astype(np.float32)
    cols["frame_index"] = frame
    cols["episode_index"] = np.full(n, episode_index, np.int64)
    cols["index"] = first_index + frame
    cols["task_index"] = np.full(n, task_index, np.int64)
    return cols


def _arrow_array(pa: Any, values: np.ndarray, dtype: str, shape: list[int]) -> Any:
    """A column as LeRobot's `datasets` features store it: a scalar for shape [1], a
    fixed-size list for 1-D shapes, nested lists for 2-D (datasets' Array2D storage)."""
    pa_type = pa.from_numpy_dtype(np.dtype(dtype))
    flat = np.ascontiguousarray(values, dtype=dtype).reshape(len(values), -1)
    if shape == [1]:
        return pa.array(flat[:, 0], type=pa_type)
    inner = pa.array(flat.reshape(-1), type=pa_type)
    if len(shape) == 1:
        return pa.FixedSizeListArray.from_arrays(inner, shape[0])
    rows, cols = shape
    n = len(values)
    level1 = pa.ListArray.from_arrays(
        pa.array(np.arange(0, n * rows + 1) * cols, pa.int32()), inner
    )
    return pa.ListArray.from_arrays(pa.array(np.arange(0, n + 1) * rows, pa.int32()), level1)


def _feature_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's per-episode statistics of one feature over its frames (axis 0)."""
    x = np.asarray(x, np.float64)
    if x.ndim == 1:
        x = x[:, None]
    out = {
        "min": x.min(0),
        "max": x.max(0),
        "mean": x.mean(0),
        "std": x.std(0),
        "count": np.array([len(x)]),
    }
    q = np.quantile(x, QUANTILES, axis=0)
    for qi, value in zip(QUANTILES, q, strict=True):
        out[f"q{round(qi * 100):02d}"] = value
    return out


class _Aggregate:
    """Dataset statistics from per-episode ones, as LeRobot aggregates them."""

    def __init__(self) -> None:
        self.parts: dict[str, list[dict[str, np.ndarray]]] = {}

    def add(self, stats: dict[str, dict[str, np.ndarray]]) -> None:
        for k, s in stats.items():
            self.parts.setdefault(k, []).append(s)

    def result(self) -> dict[str, dict[str, list]]:
        out = {}
        for k, parts in self.parts.items():
            counts = np.array([p["count"][0] for p in parts], np.float64)
            total = counts.sum()
            w = counts.reshape(-1, *([1] * parts[0]["mean"].ndim))
            means = np.stack([p["mean"] for p in parts])
            mean = (means * w).sum(0) / total
            var = ((np.stack([p["std"] for p in parts]) ** 2 + (means - mean) ** 2) * w).sum(
                0
            ) / total
            agg = {
                "min": np.min([p["min"] for p in parts], 0),
                "max": np.max([p["max"] for p in parts], 0),
                "mean": mean,
                "std": np.sqrt(var),
                "count": np.array([int(total)]),
            }
            for key in parts[0]:
                if key.startswith("q"):
                    agg[key] = (np.stack([p[key] for p in parts]) * w).sum(0) / total
            out[k] = {s: v.tolist() for s, v in agg.items()}
        return out


class _RollingParquet:
    """Parquet files under a path template, a new one (next file index, next chunk every
    CHUNKS_SIZE files) once the current one holds about `limit_mb`."""

    def __init__(self, root: Path, template: str, limit_mb: float):
        self.pa, self.pq = _pyarrow()
        self.root, self.template, self.limit = root, template, limit_mb * 2**20
        self.chunk, self.file, self.size = 0, 0, 0
        self.writer = None
        self.schema = None

    def position(self, nbytes: int) -> tuple[int, int]:
        """(chunk_index, file_index) the next table of `nbytes` goes to (moving on to the
        next file when the current one would pass the limit)."""
        if self.writer is not None and self.size + nbytes > self.limit:
            self.writer.close()
            self.writer = None
            self.file += 1
            if self.file == CHUNKS_SIZE:
                self.chunk, self.file = self.chunk + 1, 0
        return self.chunk, self.file

    def write(self, table: Any) -> tuple[int, int]:
        """Append a table (one episode's rows); returns its (chunk_index, file_index)."""
        self.position(table.nbytes)
        if self.writer is None:
            path = self.root / self.template.format(chunk_index=self.chunk, file_index=self.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            if self.schema is None:
                self.schema = table.schema
            self.writer = self.pq.ParquetWriter(path, self.schema, compression="snappy")
            self.size = 0
        self.writer.write_table(table.cast(self.schema))
        self.size += table.nbytes
        return self.chunk, self.file

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def check_export_target(source: str | Path, out: str | Path, overwrite: bool) -> Path:
    """The output directory, refused before any work: the source dataset itself or inside
    it, a file, or an existing non-empty directory without `overwrite` (and, with it, one
    that is not a LeRobot dataset: only an earlier export is replaced)."""
    if not str(out).strip():
        raise ExportError("--out names no directory (an empty path); give one")
    out = Path(out)
    src = Path(source).resolve()
    dst = out.resolve()
    if dst == src or src in dst.parents:
        raise ExportError(f"--out {out} is the dataset {source} or inside it; name another one")
    if out.exists() and not out.is_dir():
        raise ExportError(f"--out {out} is a file; name a directory")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise ExportError(
                f"--out {out} exists and is not empty; pass --overwrite to replace it"
            )
        info = out / "meta" / "info.json"
        try:
            ours = "codebase_version" in json.loads(info.read_text())
        except (OSError, ValueError):
            ours = False
        if not ours:
            raise ExportError(
                f"--out {out} is not a LeRobot dataset (no meta/info.json with a "
                "codebase_version): --overwrite replaces only an earlier export; empty it or "
                "name another directory"
            )
    probe = dst
    while not probe.exists():
        probe = probe.parent
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ExportError(f"--out {out}: no permission to write in {probe}")
    return out


def export_lerobot(
    source: str | Path,
    out: str | Path,
    cloud_points: int | None = None,
    overwrite: bool = False,
    verify: bool = True,
    repo_id: str | None = None,
) -> dict[str, Any]:
    """Write dataset `source` as a LeRobot v3 dataset at `out` (see the module docstring).
    The export is built in a temporary directory beside `out` and renamed into place.
    cloud_points: pad clouds to this many points (default: the dataset's). Returns the
    written info.json."""
    pa, pq = _pyarrow()
    out = check_export_target(source, out, overwrite)
    ds = Dataset(source, verify=verify)
    cfg = ds.info["config"]
    period = float(cfg["policy"]["control_period"])
    fps = round(1.0 / period)
    if abs(fps * period - 1.0) > 1e-9:
        raise ExportError(
            f"{source}: control period {period} s is not 1 / an integer: LeRobot stores fps as "
            "an integer"
        )
    points = int(cfg["camera"]["points"])
    cloud_points = points if cloud_points is None else int(cloud_points)
    if cloud_points < points:
        raise ExportError(
            f"--cloud-points {cloud_points} is below the dataset's {points} points per cloud; "
            "the export pads clouds, it does not drop points"
        )
    features = lerobot_features(cloud_points)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        info = _write_lerobot(pa, pq, ds, tmp, features, cloud_points, fps, repo_id or out.name)
        _replace_dir(tmp, out)
    except OSError as err:
        raise _export_failed(out, tmp, err) from None
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return info


def _replace_dir(tmp: Path, out: Path) -> None:
    """Put directory `tmp` at `out`; an earlier export there is moved aside first and
    removed only once the new one is in place."""
    old = out.with_name(f".{out.name}.{os.getpid()}.old")
    if out.exists():
        os.replace(out, old)
    os.replace(tmp, out)
    shutil.rmtree(old, ignore_errors=True)


def _export_failed(out: Path, tmp: Path, err: OSError) -> WriteFailed:
    """The WriteFailed of an export into `out` stopped by `err`, after what `tmp` holds."""
    written = sum(p.stat().st_size for p in tmp.rglob("*") if p.is_file()) if tmp.exists() else 0
    what = os.strerror(err.errno) if err.errno else str(err)
    what += f" writing {err.filename}" if err.filename else ""
    return WriteFailed(
        f"cannot write the export {out} ({what}): it stopped after {human_bytes(written)}, "
        f"and needs more{free_space_note(out)}; free space (or choose another --out) and run "
        "the same command again; nothing partial kept"
    )


def _write_lerobot(
    pa: Any,
    pq: Any,
    ds: Dataset,
    root: Path,
    features: dict[str, dict[str, Any]],
    cloud_points: int,
    fps: int,
    repo_id: str,
) -> dict[str, Any]:
    data = _RollingParquet(root, DATA_PATH, DATA_FILES_SIZE_MB)
    episodes = _RollingParquet(root, EPISODES_PATH, DATA_FILES_SIZE_MB)
    tasks: dict[str, int] = {}
    agg = _Aggregate()
    frames = 0
    e = -1
    try:
        for e, ep in enumerate(ds.episodes()):
            task = episode_task(ep.metadata)
            task_index = tasks.setdefault(task, len(tasks))
            cols = frame_columns(ep, cloud_points, e, frames, task_index, fps)
            n = len(cols["index"])
            table = pa.table(
                {k: _arrow_array(pa, cols[k], f["dtype"], f["shape"]) for k, f in features.items()}
            )
            chunk, file = data.write(table)
            stats = {k: _feature_stats(cols[k]) for k in features}
            agg.add(stats)
            row = _episode_row(ep, e, task, n, frames, chunk, file, stats)
            row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = 0, 0
            size = pa.Table.from_pylist([row]).nbytes
            c, f = episodes.position(size)
            row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = c, f
            episodes.write(pa.Table.from_pylist([row]))
            frames += n
    finally:
        data.close()
        episodes.close()
    if e < 0:
        raise ExportError(f"{ds.root} holds no ok episodes to export")
    _write_tasks(pa, pq, root, tasks)
    total = e + 1
    (root / "meta" / "stats.json").write_text(json.dumps(agg.result(), indent=1))
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": ROBOT_TYPE,
        "total_episodes": total,
        "total_frames": frames,
        "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILES_SIZE_MB,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_MB,
        "fps": fps,
        "splits": {"train": f"0:{total}"},
        "data_path": DATA_PATH,
        "video_path": None,
        "features": features,
        "drc": {
            "source": str(ds.root.resolve()),
            "format": ds.info.get("format"),
            "schema_version": ds.info.get("schema_version"),
            "physics_version": ds.info.get("physics_version"),
            "backend": ds.info.get("backend"),
            "config_digest": ds.info.get("config_digest"),
            "repo_id": repo_id,
            "field_map": FIELD_MAP,
            "cloud_points": int(ds.info["config"]["camera"]["points"]),
            "units": "SI (m, N, N·m, rad, s); world x–z plane, x along the table, z up",
        },
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    return info


def _episode_row(
    ep: Episode,
    e: int,
    task: str,
    n: int,
    first: int,
    chunk: int,
    file: int,
    stats: dict[str, dict[str, np.ndarray]],
) -> dict[str, Any]:
    m = ep.metadata
    row: dict[str, Any] = {
        "episode_index": e,
        "tasks": [task],
        "length": n,
        "data/chunk_index": chunk,
        "data/file_index": file,
        "dataset_from_index": first,
        "dataset_to_index": first + n,
    }
    for k, s in stats.items():
        for name, value in s.items():
            row[f"stats/{k}/{name}"] = np.asarray(value).tolist()
    row.update(
        {
            "drc/index": int(m["index"]),
            "drc/backend": str(m.get("backend", "")),
            "drc/seed": int(m.get("seed", 0)),
            "drc/primitive": str(m.get("primitive", "")),
            "drc/shape": str(m.get("shape", "")),
            "drc/num_vertices": int(m["num_vertices"]),
            "drc/vertices": np.asarray(m["vertices"], np.float64).tolist(),
            "drc/mass": float(m["mass"]),
            "drc/mu_ground": float(m["mu_ground"]),
            "drc/metadata": json.dumps(m, default=_json_default),
        }
    )
    return row


def _json_default(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"not JSON serializable: {type(x).__name__}")


def _write_tasks(pa: Any, pq: Any, root: Path, tasks: dict[str, int]) -> None:
    """meta/tasks.parquet as pandas writes a DataFrame indexed by task (LeRobot reads it with
    `pd.read_parquet`): columns task_index and task, with pandas metadata naming the index."""
    names = sorted(tasks, key=tasks.get)
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    table = pa.table(
        {
            "task_index": pa.array([tasks[t] for t in names], pa.int64()),
            "task": pa.array(names, pa.string()),
        }
    ).replace_schema_metadata({"pandas": json.dumps(pandas_meta)})
    path = root / "meta" / "tasks.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)
