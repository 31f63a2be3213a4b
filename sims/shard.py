"""One shard file of a dataset (see `sims.store` for the directory): written whole, read
within limits.

A shard holds every step field concatenated over its ok episodes (chunked, compressed),
`episode_offsets` (E_ok+1,) into them, per-episode arrays and each episode's metadata as
JSON (rejected episodes included, with their reason). It is built in memory (HDF5's core
driver: the same bytes h5py writes to disk) and written by `sims.diskio.write_bytes`
(temporary file, fsync, rename), so a shard on disk is complete, a full disk fails with one
message naming the bytes needed, and a writer that no longer holds the directory's lock
renames nothing into it.

Reading checks structure before it allocates by what the file declares: attributes and the
JSON datasets within byte limits, each step field's shape against the episode counts and
the schema, its dtype against the schema's.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from sims.diskio import UnsafeFile, check_regular, loads_json, write_bytes
from sims.lock import DatasetError, LockOwner
from sims.schema import SCHEMA_VERSION, STEP_FIELDS

FORMAT = "drc-dataset"
PHYSICS_VERSION = 2
"""The simulated physics a dataset was made with (its manifest and shards record it).
1 (unrecorded): each backend built its own tool and grip (the inner part of the top face,
mesh-dependent), the tool met the block with a side face, and the solver defaults were not
converged. 2: one tool for every backend (`sims.tool`): the whole top face held, the free
face opposite it meets the block, converged defaults (docs/backends.md)."""
SHARD_PATTERN = re.compile(r"shard-(\d{6})\.h5")
STAT_FIELDS = tuple(f.name for f in STEP_FIELDS if f.dtype.startswith("float"))
"""Schema fields with statistics in the manifest (the float ones, over in-contact steps)."""

MAX_ATTR_BYTES = 1 << 20
"""Largest shard attribute read (B); the episode index list of a 100 000-episode shard is
~700 kB, the others a few bytes."""
MAX_META_BYTES_PER_EPISODE = 1 << 18
"""Largest `metadata_json` per episode the shard lists (B); drc writes ~4 kB."""
MAX_STATS_BYTES = 1 << 20
"""Largest `stats_json` (B); drc writes ~4 kB."""
MAX_STEPS_PER_EPISODE = 1001
"""Most steps an episode holds: policy.max_steps ≤ 1000, plus the settled step 0."""
MAX_CLOUD_POINTS = 8192
"""Most cloud points per step (camera.points ≤ 8192)."""
MAX_EXPANSION = 100
"""Most bytes an array may hold per byte it occupies in the file: LZF, the one filter drc
writes, expands at most 264/3 = 88 times; a declared array beyond that (plus
SMALL_ARRAY_BYTES) is refused before it is read, whatever its filter or sparse chunks."""
SMALL_ARRAY_BYTES = 1 << 20
"""Bytes any array may hold regardless of its size on disk (B)."""


def check_physics_version(found: Any, where: Path) -> None:
    """Refuse data made with other physics: its labels describe another system."""
    if found != PHYSICS_VERSION:
        raise DatasetError(
            f"{where} was made with physics version {1 if found is None else found}; this drc "
            f"simulates physics version {PHYSICS_VERSION}: the tool, its grip and the "
            "simulators' defaults changed (docs/backends.md), so its labels describe another "
            "system. Regenerate it with this drc: `drc generate --config <its config> --out "
            "<new dir>` (its resolved config is in meta/config.json), or read it with the drc "
            "release that wrote it"
        )


def shard_name(k: int) -> str:
    return f"shard-{k:06d}.h5"


class RunningStats:
    """Mean, std, min, max over the leading axes of arrays, per trailing component."""

    def __init__(self) -> None:
        self.n = 0
        self.sum: np.ndarray | None = None
        self.sumsq: np.ndarray | None = None
        self.min: np.ndarray | None = None
        self.max: np.ndarray | None = None

    def add(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64)
        x = x.reshape(-1, x.shape[-1]) if x.ndim > 1 else x.reshape(-1, 1)
        if not len(x):
            return
        s, ss, lo, hi = x.sum(0), (x**2).sum(0), x.min(0), x.max(0)
        if self.sum is None:
            self.sum, self.sumsq, self.min, self.max = s, ss, lo, hi
        else:
            self.sum += s
            self.sumsq += ss
            self.min = np.minimum(self.min, lo)
            self.max = np.maximum(self.max, hi)
        self.n += len(x)

    def merge(self, d: dict[str, Any]) -> None:
        if d["count"] == 0:
            return
        other = RunningStats()
        other.n, other.sum, other.sumsq = d["count"], np.array(d["sum"]), np.array(d["sumsq"])
        other.min, other.max = np.array(d["min"]), np.array(d["max"])
        if self.sum is None:
            self.__dict__.update(other.__dict__)
        else:
            self.n += other.n
            self.sum += other.sum
            self.sumsq += other.sumsq
            self.min = np.minimum(self.min, other.min)
            self.max = np.maximum(self.max, other.max)

    def to_dict(self) -> dict[str, Any]:
        if self.sum is None:
            return {"count": 0}
        mean = self.sum / self.n
        std = np.sqrt(np.maximum(self.sumsq / self.n - mean**2, 0.0))
        return {
            "count": self.n,
            "mean": mean.tolist(),
            "std": std.tolist(),
            "min": self.min.tolist(),
            "max": self.max.tolist(),
            "sum": self.sum.tolist(),
            "sumsq": self.sumsq.tolist(),
        }


def episode_stats(steps: dict[str, np.ndarray], stats: dict[str, RunningStats]) -> None:
    """Add one ok episode's in-contact steps of every STAT_FIELDS field to running stats."""
    touch = steps["tool_in_contact"]
    for name in STAT_FIELDS:
        stats.setdefault(name, RunningStats()).add(steps[name][touch])


def shard_image(shard_index: int, digest: str, results: Sequence[Any]) -> bytes:
    """The bytes of the shard file of EpisodeResults `results` (built in memory)."""
    ok = [r for r in results if r.status == "ok"]
    stats: dict[str, RunningStats] = {}
    h = h5py.File(f"shard-{shard_index}.h5", "w", driver="core", backing_store=False,
                  track_order=True)  # fmt: skip
    try:
        h.attrs.update(
            format=FORMAT,
            schema_version=SCHEMA_VERSION,
            physics_version=PHYSICS_VERSION,
            shard_index=shard_index,
            config_digest=digest,
            episode_indices=json.dumps([r.spec.index for r in results]),
        )
        offsets = np.cumsum([0] + [r.num_steps for r in ok]).astype(np.int64)
        h.create_dataset("episode_offsets", data=offsets, track_times=False)
        steps_group = h.create_group("steps")
        for f in STEP_FIELDS:
            parts = [r.steps[f.name] for r in ok]
            data = np.concatenate(parts) if parts else np.zeros((0,), f.dtype)
            steps_group.create_dataset(
                f.name,
                data=data,
                chunks=True if data.size else None,
                compression="lzf" if data.size else None,
                track_times=False,
            )
        ep = h.create_group("episodes")
        ep.create_dataset("index", data=np.array([r.spec.index for r in ok], np.int64))
        meta = json.dumps([r.metadata for r in results])
        h.create_dataset("metadata_json", data=np.frombuffer(meta.encode(), np.uint8))
        for r in ok:
            episode_stats(r.steps, stats)
        h.create_dataset(
            "stats_json",
            data=np.frombuffer(
                json.dumps({k: v.to_dict() for k, v in stats.items()}).encode(), np.uint8
            ),
        )
        h.attrs["complete"] = True
        h.flush()
        return h.id.get_file_image()
    finally:
        h.close()


def write_shard(
    path: Path,
    shard_index: int,
    digest: str,
    results: Sequence[Any],
    owner: LockOwner | None = None,
) -> dict:
    """Write one shard atomically from EpisodeResults; returns its summary (counts, the
    SHA-256 of the file written and its `stat_key`). `owner`: the lock the writer holds,
    checked before the rename (a process whose writer is gone writes nothing)."""
    import hashlib

    from sims.store import stat_key

    image = shard_image(shard_index, digest, results)
    write_bytes(path, image, owner.check if owner is not None else None)
    ok = [r for r in results if r.status == "ok"]
    return {
        "file": path.name,
        "episodes": len(results),
        "ok": len(ok),
        "steps": int(sum(r.num_steps for r in ok)),
        "rejected": [
            {"index": r.metadata["index"], "reason": r.metadata["reason"]}
            for r in results
            if r.status != "ok"
        ],
        "sha256": hashlib.sha256(image).hexdigest(),
        "stat": stat_key(path),
    }


# ----------------------------------------------------------------------------- reading
def open_shard(path: Path, root: Path | None = None) -> h5py.File:
    """Open shard `path` for reading (a regular file inside `root`), header checked."""
    try:
        check_regular(path, root, "shard")
    except UnsafeFile as err:
        raise DatasetError(str(err)) from None
    try:
        h = h5py.File(path, "r")
    except Exception as err:
        raise DatasetError(f"shard {path} is corrupt or truncated ({err})") from None
    try:
        check_shard_header(h, path)
    except BaseException:
        h.close()
        raise
    return h


def read_attr(h: h5py.File, name: str, path: Path, default: Any = None) -> Any:
    """Attribute `name` of an open shard, refused if it declares more than MAX_ATTR_BYTES."""
    if name not in h.attrs:
        return default
    size = h.attrs.get_id(name).get_storage_size()
    if size > MAX_ATTR_BYTES:
        raise DatasetError(
            f"shard {path}: attribute `{name}` declares {size} bytes, more than the "
            f"{MAX_ATTR_BYTES} allowed: not a shard drc wrote"
        )
    return h.attrs[name]


def check_shard_header(h: h5py.File, path: Path) -> None:
    fmt = read_attr(h, "format", path)
    if fmt != FORMAT:
        raise DatasetError(f"{path} is not a drc dataset shard (format {fmt!r})")
    version = read_attr(h, "schema_version", path)
    if version != SCHEMA_VERSION:
        raise DatasetError(
            f"{path} has schema version {version}, this drc reads {SCHEMA_VERSION}: regenerate "
            "the dataset with this version (`drc generate`), or read it with the drc release "
            "that wrote it"
        )
    check_physics_version(read_attr(h, "physics_version", path), path)
    if not read_attr(h, "complete", path, False):
        raise DatasetError(f"shard {path} was not finished; delete it and generate again")


def _dataset(h: h5py.File, name: str, path: Path) -> h5py.Dataset:
    d = h.get(name)
    if not isinstance(d, h5py.Dataset):
        raise DatasetError(f"shard {path} has no dataset `{name}`: not a complete drc shard")
    return d


def check_allocation(d: h5py.Dataset, path: Path) -> None:
    """Refuse an array that declares far more bytes than the file stores for it (see
    MAX_EXPANSION): reading it would allocate what the file only claims."""
    declared = d.size * d.dtype.itemsize
    stored = d.id.get_storage_size()
    if declared > MAX_EXPANSION * stored + SMALL_ARRAY_BYTES:
        raise DatasetError(
            f"shard {path}: `{d.name.lstrip('/')}` declares shape {d.shape} ({declared} bytes) "
            f"but the file stores {stored} bytes of it: not a shard drc wrote; nothing "
            "was read from it"
        )


def read_json_dataset(h: h5py.File, name: str, path: Path, limit: int) -> Any:
    """The JSON stored as bytes in dataset `name` (uint8, 1-D, at most `limit` bytes)."""
    d = _dataset(h, name, path)
    if d.dtype != np.uint8 or d.ndim != 1 or d.size > limit:
        raise DatasetError(
            f"shard {path}: `{name}` is {d.dtype} of shape {d.shape}; a drc shard stores it as "
            f"uint8 bytes, at most {limit} here: not a shard drc wrote"
        )
    check_allocation(d, path)
    try:
        return loads_json(bytes(d[()]), f"{path}:{name}")
    except UnsafeFile as err:
        raise DatasetError(str(err)) from None


def episode_indices(h: h5py.File, path: Path) -> list[int]:
    """The shard's `episode_indices` attribute (every episode, rejected ones included)."""
    raw = read_attr(h, "episode_indices", path)
    try:
        indices = json.loads(raw)
    except (TypeError, ValueError):
        indices = None
    if not (isinstance(indices, list) and all(type(i) is int for i in indices)):
        raise DatasetError(f"shard {path}: `episode_indices` is not a list of episode numbers")
    return indices


def read_metadata(h: h5py.File, path: Path, episodes: int | None = None) -> list[dict]:
    """Every episode's metadata, within MAX_META_BYTES_PER_EPISODE × the episodes the shard
    (or, given, the manifest) lists."""
    n = len(episode_indices(h, path)) if episodes is None else episodes
    meta = read_json_dataset(h, "metadata_json", path, max(n, 1) * MAX_META_BYTES_PER_EPISODE)
    if not (isinstance(meta, list) and all(isinstance(m, dict) for m in meta)):
        raise DatasetError(f"shard {path}: `metadata_json` is not a list of episode records")
    if len(meta) != n:
        raise DatasetError(f"shard {path} holds {len(meta)} episode records, it lists {n}")
    for m in meta:
        if m.get("status") == "ok" and not all(k in m for k in ("index", "primitive", "shape")):
            raise DatasetError(f"shard {path}: an episode record lacks index/primitive/shape")
    return meta


def read_offsets(h: h5py.File, path: Path, ok: int) -> np.ndarray:
    """`episode_offsets` (ok + 1,) int64, starting at 0 and never decreasing, each episode
    at most MAX_STEPS_PER_EPISODE long."""
    d = _dataset(h, "episode_offsets", path)
    if d.shape != (ok + 1,) or d.dtype.kind not in "iu":
        raise DatasetError(
            f"shard {path}: `episode_offsets` is {d.dtype} of shape {d.shape}; its {ok} ok "
            f"episodes need ({ok + 1},) integers"
        )
    check_allocation(d, path)
    off = d[()].astype(np.int64)
    steps = np.diff(off)
    if off[0] != 0 or (steps < 0).any() or (steps > MAX_STEPS_PER_EPISODE).any():
        raise DatasetError(
            f"shard {path}: `episode_offsets` are not episode boundaries (from 0, each "
            f"episode 0–{MAX_STEPS_PER_EPISODE} steps)"
        )
    return off


def check_step_fields(h: h5py.File, path: Path, names: Sequence[str], steps: int) -> None:
    """Refuse step fields whose declared shape or dtype is not the schema's for `steps`
    steps, before any is read."""
    schema = {f.name: f for f in STEP_FIELDS}
    group = h.get("steps")
    if not isinstance(group, h5py.Group):
        raise DatasetError(f"shard {path} has no `steps` group: not a complete drc shard")
    for name in names:
        f = schema[name]
        d = group.get(name)
        if not isinstance(d, h5py.Dataset):
            raise DatasetError(f"shard {path} has no step field `steps/{name}`")
        dims = (steps, *f.shape)
        ok_shape = len(d.shape) == len(dims) and all(
            (0 < got <= MAX_CLOUD_POINTS) if want == "N" else got == want
            for got, want in zip(d.shape, dims, strict=True)
        )
        if (steps == 0 and d.size == 0) or (ok_shape and d.dtype == np.dtype(f.dtype)):
            check_allocation(d, path)
            continue
        raise DatasetError(
            f"shard {path}: `steps/{name}` is {d.dtype} of shape {d.shape}; the schema and "
            f"its {steps} steps say {f.dtype} of shape {dims}: not a shard drc wrote"
        )


def shard_summary(path: Path, root: Path | None = None) -> dict[str, Any]:
    """Counts of a shard; raises DatasetError if the file is not a complete drc shard."""
    try:
        with open_shard(path, root) as h:
            meta = read_metadata(h, path)
            ok = sum(m.get("status") == "ok" for m in meta)
            offsets = read_offsets(h, path, ok)
    except DatasetError:
        raise
    except Exception as err:
        raise DatasetError(
            f"shard {path} is corrupt or truncated ({type(err).__name__}: {err}); delete it and "
            "run `drc generate` again with the same config to regenerate it"
        ) from None
    return {
        "file": path.name,
        "episodes": len(meta),
        "ok": ok,
        "steps": int(offsets[-1]),
        "rejected": [
            {"index": m.get("index"), "reason": m.get("reason")}
            for m in meta
            if m.get("status") != "ok"
        ],
    }


def last_episode(path: Path) -> int:
    """Largest episode index a shard file holds (-1 if it cannot be read)."""
    try:
        with open_shard(path) as h:
            return max(episode_indices(h, path), default=-1)
    except Exception:
        return -1


def check_finite(
    path: Path, data: dict[str, np.ndarray], offsets: np.ndarray, meta: list[dict]
) -> None:
    """Refuse non-finite float labels (the writer never stores any), naming the episode."""
    for name, arr in data.items():
        if arr.dtype.kind != "f":
            continue
        bad = ~np.isfinite(arr)
        if not bad.any():
            continue
        step = int(np.flatnonzero(bad.reshape(len(arr), -1).any(1))[0])
        row = int(np.searchsorted(offsets, step, side="right")) - 1
        index = meta[row]["index"] if 0 <= row < len(meta) else "?"
        raise DatasetError(
            f"shard {path}: episode #{index} has {int(bad.sum())} non-finite value(s) in "
            f"`{name}` (step {step - int(offsets[max(row, 0)])}); stored labels are always "
            "finite, so the shard was altered after it was written: delete it and run "
            "`drc generate` with the same config and --out to regenerate it"
        )
