"""The dataset store: HDF5 shards (h5py) plus a manifest, versioned and self-describing.

Layout of a dataset directory:
    meta/info.json        manifest: format, schema version, resolved generation config,
                          versions, counts, shard list with SHA-256, statistics of the
                          float fields over in-contact steps
    meta/checksums.json   each shard's SHA-256 as computed when it was written, with the
                          file's stat at its last verification (a cache: see ChecksumRecord)
    data/shard-000000.h5  episodes [F + k·S, F + (k+1)·S) of the dataset, S = episodes_per_shard,
                          F = generate.first_episode (0 unless a dataset starts later)
    .drc-lock             the writer's exclusive lock (fcntl.flock) and who holds it

A shard holds every step field concatenated over its ok episodes (chunked, compressed),
`episode_offsets` (E_ok+1,) into them, per-episode arrays and each episode's metadata as
JSON (rejected episodes included, with their reason). Shards are written to a temporary
file and renamed, so a shard on disk is complete; an interrupted generation resumes by
skipping the shards that exist and match their recorded checksum. One writer at a time
holds the directory's lock (`DatasetLock`). Readers check the format and schema version
and, unless told not to, the checksums, the shard set and the finiteness of what they read.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import socket
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from sims.config import BACKENDS
from sims.jsonio import write_json
from sims.schema import SCHEMA_VERSION, STEP_FIELDS, describe_schema

FORMAT = "drc-dataset"
PHYSICS_VERSION = 2
"""The simulated physics a dataset was made with (its manifest and shards record it).
1 (unrecorded): each backend built its own tool and grip (the inner part of the top face,
mesh-dependent), the tool met the block with a side face, and the solver defaults were not
converged. 2: one tool for every backend (`sims.tool`): the whole top face held, the free
face opposite it meets the block, converged defaults (docs/backends.md)."""
BACKEND_PHYSICS: dict[str, int] = {"warp": 1}
"""Revisions of one backend's own physics on top of PHYSICS_VERSION: a change of what a
default means that only that backend's data see bumps its entry here instead of
PHYSICS_VERSION, so the other backends' datasets stay valid. It is part of that backend's
config digest and of its manifests (`backend_physics`); readers refuse a dataset whose
backends' revisions differ. warp 1: VBD's material damping has the Kelvin–Voigt meaning of
Drake's and MuJoCo's (the held particles driven inside the solver's step; damping β·E/4),
and its iterations are chosen per mesh (80 at 3 cells: the tilted tool rests within the
rules; docs/backends.md)."""
MANIFEST = Path("meta") / "info.json"
CHECKSUMS = Path("meta") / "checksums.json"
CHECKSUMS_FORMAT = "drc-checksums"
LOCK_NAME = ".drc-lock"
SHARD_PATTERN = re.compile(r"shard-(\d{6})\.h5")
STAT_FIELDS = tuple(f.name for f in STEP_FIELDS if f.dtype.startswith("float"))
"""Schema fields with statistics in the manifest (the float ones, over in-contact steps)."""


class DatasetError(RuntimeError):
    """A dataset or shard that cannot be used as it is; the message says why and what to do."""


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


def backend_physics(backend: str) -> dict[str, int]:
    """The BACKEND_PHYSICS revisions of a dataset's `backend` ("a+b" for a derived one)."""
    return {b: BACKEND_PHYSICS[b] for b in backend.split("+") if b in BACKEND_PHYSICS}


def check_backend_physics(info: dict[str, Any], where: Path) -> None:
    """Refuse a manifest whose backends' physics revisions are not this drc's."""
    want = backend_physics(str(info.get("backend", "")))
    found = info.get("backend_physics", {})
    if found != want:
        names = ", ".join(sorted(set(want) | set(found)))
        raise DatasetError(
            f"{where} was made with {names} physics revision {found or 'none'}; this drc "
            f"simulates {want or 'none'}: the default physics of {names} changed "
            "(docs/backends.md, sims.store.BACKEND_PHYSICS), so its labels describe another "
            "system. Regenerate it with this drc: `drc generate --config <its config> --out "
            "<new dir>` (its resolved config is in meta/config.json), or read it with the drc "
            "release that wrote it"
        )


def shard_name(k: int) -> str:
    return f"shard-{k:06d}.h5"


def shard_files(root: Path) -> dict[int, Path]:
    """Shard files on disk in `root/data`, by shard index (temporary files excluded)."""
    data = Path(root) / "data"
    if not data.is_dir():
        return {}
    out = {}
    for p in data.iterdir():
        m = SHARD_PATTERN.fullmatch(p.name)
        if m:
            out[int(m.group(1))] = p
    return dict(sorted(out.items()))


GENERATION_SECTIONS = ("seed", "tool", "scene", "policy", "camera")
"""Config sections that decide a dataset's contents, besides `sim` (see `config_digest`)."""


def _changed(value: Any, default: Any) -> Any:
    """The part of JSON `value` that differs from `default`: a table keeps only its changed
    entries (recursively; entries `default` lacks are kept whole), anything else is kept
    unless equal. Returns `_SAME` when nothing differs."""
    if isinstance(value, dict) and isinstance(default, dict):
        out = {}
        for key, v in value.items():
            diff = _changed(v, default[key]) if key in default else v
            if diff is not _SAME:
                out[key] = diff
        return out or _SAME
    return _SAME if value == default else value


_SAME = object()
"""`_changed`'s answer for a value equal to its default."""


def generation_content(config: dict[str, Any]) -> dict[str, Any]:
    """What decides a dataset's contents, from a resolved config (JSON dict): the fields of
    the scene, tool, policy and camera sections, the seed, `sim` with the options of its own
    backend only, and `generate.episodes_per_shard` — each **only where it differs from its
    default** — plus PHYSICS_VERSION and the backend's BACKEND_PHYSICS revision, if it has
    one. Worker counts, paths, executors, other backends' options and the learning sections
    do not change the data, so they are not in it.

    The rule: a field left at its default is not hashed, so a field added with a default
    that reproduces the old data (or removed while at its default) leaves every existing
    dataset's digest as it was. The meaning of a default is pinned by PHYSICS_VERSION:
    whoever changes a default's value or meaning bumps it (readers then refuse older data
    with how to regenerate it), or, for a change only one backend's data see, that
    backend's BACKEND_PHYSICS revision."""
    from sims.config import GenerationConfig

    sim = {
        k: v
        for k, v in config["sim"].items()
        if k == config["sim"]["backend"] or not isinstance(v, dict)
    }
    content = {k: config[k] for k in GENERATION_SECTIONS}
    content["sim"] = sim
    content["generate"] = {"episodes_per_shard": config["generate"]["episodes_per_shard"]}
    changed = _changed(content, GenerationConfig().model_dump(mode="json"))
    return {
        **({} if changed is _SAME else changed),
        "physics_version": PHYSICS_VERSION,
        **_revision(config["sim"]["backend"]),
    }


def _revision(backend: str) -> dict[str, int]:
    """The digest's entry for a backend with a BACKEND_PHYSICS revision (none for the others,
    whose digests stay what they were)."""
    rev = BACKEND_PHYSICS.get(backend)
    return {"backend_physics": rev} if rev else {}


def content_digest(payload: Any) -> str:
    """16 hex digits of the SHA-256 of `payload` as JSON with sorted keys."""
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def config_digest(config: dict[str, Any]) -> str:
    """Digest of `generation_content(config)`: equal digests, equal data."""
    return content_digest(generation_content(config))


def config_digest_v1(config: dict[str, Any]) -> str:
    """The digest datasets written before the rule of `generation_content` carry: every field
    of those sections, defaults included (`physics_version` 2). Such a dataset is the data of
    `config` if its digest is this one; `digest_matches` accepts both."""
    sim = {
        k: v for k, v in config["sim"].items() if k not in BACKENDS or k == config["sim"]["backend"]
    }
    content = {k: config[k] for k in GENERATION_SECTIONS}
    content["sim"] = sim
    content["episodes_per_shard"] = config["generate"]["episodes_per_shard"]
    content["physics_version"] = PHYSICS_VERSION
    content.update(_revision(config["sim"]["backend"]))
    return content_digest(content)


def digest_matches(found: Any, config: dict[str, Any]) -> bool:
    """Whether a dataset or shard with config digest `found` holds the data of `config`."""
    return found in (config_digest(config), config_digest_v1(config))


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def stat_key(path: Path) -> list[int]:
    """(size B, mtime ns, ctime ns, inode) of a file: any write, copy or replacement changes
    it, and ctime cannot be set back by hand."""
    st = Path(path).stat()
    return [st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino]


class ChecksumRecord:
    """`meta/checksums.json`: per shard file, the SHA-256 the writer computed right after
    writing it, and the file's `stat_key` when that hash was last confirmed. A shard whose
    stat is unchanged is not hashed again, so verifying a dataset costs one hash per shard
    per change. Saving is best effort for readers (a read-only dataset stays readable)."""

    def __init__(self, root: str | Path):
        self.path = Path(root) / CHECKSUMS
        self.entries: dict[str, dict[str, Any]] = {}
        self.dirty = False
        try:
            data = json.loads(self.path.read_text())
        except (OSError, ValueError):
            return
        if isinstance(data, dict) and data.get("format") == CHECKSUMS_FORMAT:
            for name, e in (data.get("shards") or {}).items():
                if isinstance(e, dict) and isinstance(e.get("sha256"), str):
                    self.entries[name] = {"sha256": e["sha256"], "stat": e.get("stat")}

    def sha256(self, name: str) -> str | None:
        """The recorded SHA-256 of shard file `name`, if any."""
        e = self.entries.get(name)
        return e["sha256"] if e else None

    def add(self, name: str, sha256: str, stat: list[int] | None) -> None:
        self.entries[name] = {"sha256": sha256, "stat": stat}
        self.dirty = True

    def drop(self, name: str) -> None:
        if self.entries.pop(name, None) is not None:
            self.dirty = True

    def matches(self, path: Path, expected: str) -> bool:
        """Whether file `path` has SHA-256 `expected`; hashes it unless its stat is the one
        recorded with that same hash."""
        key = stat_key(path)
        e = self.entries.get(path.name)
        if e and e["sha256"] == expected and e["stat"] == key:
            return True
        if sha256_file(path) != expected:
            return False
        self.add(path.name, expected, key)
        return True

    def save(self, required: bool = False) -> None:
        """Write the record atomically; `required=False` ignores an unwritable directory."""
        if not self.dirty:
            return
        data = {"format": CHECKSUMS_FORMAT, "shards": dict(sorted(self.entries.items()))}
        try:
            write_json(self.path, data)
            self.dirty = False
        except OSError:
            if required:
                raise


_HELD_LOCKS: set[str] = set()
"""Dataset directories whose lock this process holds (readers here need not wait for it)."""


def _lock_key(root: Path) -> str:
    return str(root.resolve())


def _holder_text(raw: str) -> str:
    try:
        h = json.loads(raw)
        return (
            f"pid {h['pid']} on {h['host']} (`{h['command']}`, started {h['started']})"
            if isinstance(h, dict)
            else "another process"
        )
    except (ValueError, KeyError):
        return "another process"


class DatasetLock:
    """Exclusive lock on a dataset directory for one writer (`fcntl.flock` on
    `DIR/.drc-lock`, released when the holder exits or dies). The lock file names its
    holder, so a second writer is refused with who holds it. Creates the directory."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.path = self.root / LOCK_NAME
        self.fd: int | None = None

    def __enter__(self) -> DatasetLock:
        import fcntl

        try:
            self.root.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise DatasetError(
                f"cannot create the dataset directory {self.root} ({err.strerror}: "
                f"{err.filename}); choose a writable directory (--out / generate.out)"
            ) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder_text(os.pread(fd, 4096, 0).decode(errors="replace"))
            os.close(fd)
            raise DatasetError(
                f"{self.root} is locked by another writer: {holder}; wait for it to finish "
                "(a later run resumes what it leaves), or write to another --out"
            ) from None
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "command": " ".join(["drc", *sys.argv[1:]]),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        self.fd = fd
        _HELD_LOCKS.add(_lock_key(self.root))
        return self

    def __exit__(self, *exc: Any) -> None:
        import fcntl

        if self.fd is None:
            return
        _HELD_LOCKS.discard(_lock_key(self.root))
        os.ftruncate(self.fd, 0)
        fcntl.flock(self.fd, fcntl.LOCK_UN)
        os.close(self.fd)
        self.fd = None


def writer_of(root: str | Path) -> str | None:
    """Who holds the write lock of dataset `root` (None: no writer, or this process)."""
    import fcntl

    root = Path(root)
    path = root / LOCK_NAME
    if _lock_key(root) in _HELD_LOCKS:
        return None
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return _holder_text(os.pread(fd, 4096, 0).decode(errors="replace"))
    finally:
        os.close(fd)  # closing releases a shared lock taken above
    return None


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


def write_shard(path: Path, shard_index: int, digest: str, results: Sequence[Any]) -> dict:
    """Write one shard atomically from EpisodeResults; returns its summary (counts, the
    SHA-256 of the file written and its `stat_key`)."""
    ok = [r for r in results if r.status == "ok"]
    tmp = path.with_name(path.name + ".tmp")
    path.parent.mkdir(parents=True, exist_ok=True)
    stats: dict[str, RunningStats] = {}
    with h5py.File(tmp, "w", track_order=True) as h:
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
    os.replace(tmp, path)
    summary = shard_summary(path)
    summary["sha256"] = sha256_file(path)
    summary["stat"] = stat_key(path)
    return summary


def shard_summary(path: Path) -> dict[str, Any]:
    """Counts of a shard; raises DatasetError if the file is not a complete drc shard."""
    try:
        with h5py.File(path, "r") as h:
            check_shard_header(h, path)
            meta = json.loads(bytes(h["metadata_json"][()]).decode())
            offsets = h["episode_offsets"][()]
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
        "ok": sum(m["status"] == "ok" for m in meta),
        "steps": int(offsets[-1]),
        "rejected": [
            {"index": m["index"], "reason": m["reason"]} for m in meta if m["status"] != "ok"
        ],
    }


def check_shard_header(h: h5py.File, path: Path) -> None:
    if h.attrs.get("format") != FORMAT:
        raise DatasetError(f"{path} is not a drc dataset shard (format {h.attrs.get('format')!r})")
    version = h.attrs.get("schema_version")
    if version != SCHEMA_VERSION:
        raise DatasetError(
            f"{path} has schema version {version}, this drc reads {SCHEMA_VERSION}: regenerate "
            "the dataset with this version (`drc generate`), or read it with the drc release "
            "that wrote it"
        )
    check_physics_version(h.attrs.get("physics_version"), path)
    if not h.attrs.get("complete", False):
        raise DatasetError(f"shard {path} was not finished; delete it and generate again")


def write_manifest(root: Path, info: dict[str, Any]) -> None:
    """Write `root/meta/info.json` atomically."""
    write_json(root / MANIFEST, info)


def assemble_manifest(
    root: Path, base: dict[str, Any], num_shards: int, record: ChecksumRecord | None = None
) -> dict[str, Any]:
    """Build meta/info.json from the finished shards: counts, checksums, stats.

    `record`: the SHA-256 of each shard as computed when it was written (the generation
    driver's); every shard must still match it. Without one, the shards are hashed now
    (a writer that has just written them) and meta/checksums.json is started from that."""
    own = record is None
    record = ChecksumRecord(root) if own else record
    shards, stats = [], {}
    totals = {"episodes": 0, "ok": 0, "rejected": 0, "steps": 0}
    by_kind: dict[str, int] = {}
    for k in range(num_shards):
        path = root / "data" / shard_name(k)
        s = shard_summary(path)
        if own:
            record.add(path.name, sha256_file(path), stat_key(path))
        expected = record.sha256(path.name)
        if expected is None or not record.matches(path, expected):
            raise DatasetError(
                f"shard {path} changed after it was written (its SHA-256 is not the one "
                f"recorded in {root / CHECKSUMS}); run `drc generate` again with the same "
                "config and --out to regenerate it"
            )
        s["sha256"] = expected
        shards.append(s)
        totals["episodes"] += s["episodes"]
        totals["ok"] += s["ok"]
        totals["rejected"] += s["episodes"] - s["ok"]
        totals["steps"] += s["steps"]
        with h5py.File(path, "r") as h:
            for name, d in json.loads(bytes(h["stats_json"][()]).decode()).items():
                if name in STAT_FIELDS:  # shards of older drc versions hold more
                    stats.setdefault(name, RunningStats()).merge(d)
            for m in json.loads(bytes(h["metadata_json"][()]).decode()):
                if m["status"] == "ok":
                    key = f"{m['primitive']}/{m['shape']}"
                    by_kind[key] = by_kind.get(key, 0) + 1
    info = {
        "format": FORMAT,
        "schema_version": SCHEMA_VERSION,
        "physics_version": PHYSICS_VERSION,
        "backend_physics": backend_physics(str(base.get("backend", ""))),
        **base,
        "counts": {**totals, "ok_by_primitive_shape": dict(sorted(by_kind.items()))},
        "schema": describe_schema(),
        "stats": {
            k: {kk: vv for kk, vv in v.to_dict().items() if kk not in ("sum", "sumsq")}
            for k, v in stats.items()
        },
        "shards": shards,
    }
    record.save(required=True)
    write_manifest(root, info)
    return info


@dataclass
class Episode:
    """One ok episode read back: metadata dict and step arrays (schema fields)."""

    metadata: dict[str, Any]
    steps: dict[str, np.ndarray]


MANIFEST_KEYS = {"shards": list, "counts": dict, "stats": dict, "config": dict}
"""Manifest entries every reader relies on, with their JSON types."""


def backend_settings(info: dict[str, Any], backend: str) -> dict[str, Any]:
    """The settings of `backend` in a dataset manifest: a generated dataset holds its one
    backend's flat; a derived one (`info["derived"]`, written by crossval) holds each source
    backend's under its name."""
    settings = info.get("backend_settings", {})
    return settings.get(backend, {}) if "derived" in info else settings


def read_manifest(root: str | Path) -> dict[str, Any]:
    """`root/meta/info.json`, checked for format, schema version and the entries readers use;
    raises DatasetError naming what is wrong and how to rebuild it."""
    root = Path(root)
    path = root / MANIFEST
    if not path.is_file():
        raise DatasetError(
            f"{root} has no {MANIFEST}: not a drc dataset, or its generation has not "
            "finished (run `drc generate` with the same config and --out to resume)"
        )
    try:
        info = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DatasetError(f"{path} is not valid JSON ({err})") from None
    config = root / "meta" / "config.json"
    rebuild = (
        f"rebuild it: run `drc generate` with the dataset's config ({config}) and --out {root}"
    )
    if not isinstance(info, dict):
        raise DatasetError(
            f"{path} is not a drc manifest (a JSON object expected, found a JSON "
            f"{type(info).__name__}); {rebuild}"
        )
    if info.get("format") != FORMAT:
        raise DatasetError(f"{root} is not a drc dataset (format {info.get('format')!r})")
    if info.get("schema_version") != SCHEMA_VERSION:
        raise DatasetError(
            f"{root} has schema version {info.get('schema_version')}, this drc "
            f"reads {SCHEMA_VERSION}: regenerate it with `drc generate`"
        )
    check_physics_version(info.get("physics_version"), root)
    check_backend_physics(info, root)
    for key, kind in MANIFEST_KEYS.items():
        if not isinstance(info.get(key), kind):
            what = "has no" if key not in info else f"has a {type(info[key]).__name__} as"
            raise DatasetError(
                f"{path} {what} `{key}` (a JSON {'array' if kind is list else 'object'} "
                f"expected): the manifest is damaged; {rebuild}"
            )
    for i, sh in enumerate(info["shards"]):
        if not (
            isinstance(sh, dict)
            and isinstance(sh.get("file"), str)
            and isinstance(sh.get("sha256"), str)
        ):
            raise DatasetError(
                f"{path}: `shards[{i}]` lacks its `file` or `sha256`: the manifest is damaged; "
                f"{rebuild}"
            )
    return info


class Dataset:
    """Read a finished dataset directory; checks format and schema version and, with
    `verify` (the default), that no writer holds it, that its shard files are the ones the
    manifest lists, that each matches its SHA-256 (hashed once per change, see
    ChecksumRecord) and that every float label read is finite. Iterate episodes with
    `episodes()`; `info` is the manifest."""

    def __init__(self, root: str | Path, verify: bool = True):
        self.root = Path(root)
        if verify:
            self.check_no_writer()
        self.info = read_manifest(self.root)
        self.shard_paths = [self.root / "data" / s["file"] for s in self.info["shards"]]
        self.verified = verify
        if verify:
            self.verify()

    def check_no_writer(self) -> None:
        """Refuse a dataset whose write lock is held (by another process)."""
        holder = writer_of(self.root)
        if holder:
            raise DatasetError(
                f"{self.root} is being written by {holder}: wait until it finishes, then "
                "read it (or pass --no-verify to read it as it is now)"
            )

    def verify(self) -> None:
        """Refuse a dataset being written, a shard set that differs from the manifest's and
        any shard whose SHA-256 differs from the manifest's."""
        self.check_no_writer()
        listed = [p.name for p in self.shard_paths]
        on_disk = {p.name: p for p in shard_files(self.root).values()}
        for p in self.shard_paths:
            if p.name not in on_disk:
                raise DatasetError(f"shard {p} listed in the manifest is missing")
        extra = sorted(set(on_disk) - set(listed))
        if extra:
            last = max((_last_episode(on_disk[n]) for n in on_disk), default=-1)
            hint = f" (generate.episodes = {last + 1})" if last >= 0 else ""
            raise DatasetError(
                f"{self.root / 'data'} holds {len(extra)} shard(s) that {self.root / MANIFEST} "
                f"does not list ({', '.join(extra[:5])}{' …' if len(extra) > 5 else ''}; it "
                f"lists {len(listed)} of {len(on_disk)}): the manifest is stale or was edited; "
                f"rebuild it with `drc generate` on this directory{hint}, or move the extra "
                "shards away"
            )
        record = ChecksumRecord(self.root)
        try:
            for s, p in zip(self.info["shards"], self.shard_paths, strict=True):
                if not record.matches(p, s["sha256"]):
                    raise DatasetError(
                        f"shard {p} does not match its checksum in {self.root / MANIFEST}: it "
                        "changed since written (corrupt or edited); run `drc generate` with the "
                        "same config and --out to verify and regenerate it"
                    )
        finally:
            record.save()

    def check_counts(self) -> None:
        """Refuse a manifest whose counts differ from what its shards hold."""
        actual = {"episodes": 0, "ok": 0, "rejected": 0, "steps": 0}
        for s, p in zip(self.info["shards"], self.shard_paths, strict=True):
            got = shard_summary(p)
            for key in ("episodes", "ok", "steps"):
                if key in s and s[key] != got[key]:
                    raise DatasetError(
                        f"{self.root / MANIFEST} says shard {p.name} holds {key} = {s[key]}, "
                        f"the shard holds {got[key]}: the manifest is stale or was edited; "
                        "rebuild it with `drc generate` on this directory"
                    )
            actual["episodes"] += got["episodes"]
            actual["ok"] += got["ok"]
            actual["rejected"] += got["episodes"] - got["ok"]
            actual["steps"] += got["steps"]
        counts = self.info["counts"]
        for key, value in actual.items():
            if counts.get(key) != value:
                raise DatasetError(
                    f"{self.root / MANIFEST} says counts.{key} = {counts.get(key)}, its shards "
                    f"hold {value}: the manifest is stale or was edited; rebuild it with "
                    "`drc generate` on this directory"
                )
        wanted = self.info["config"].get("generate", {}).get("episodes")
        if "derived" not in self.info and wanted is not None and wanted != actual["episodes"]:
            raise DatasetError(
                f"{self.root} holds {actual['episodes']} episodes but its config asks "
                f"generate.episodes = {wanted}: shards are missing from the manifest; run "
                f"`drc generate` on this directory with --episodes {wanted} to finish it"
            )

    @property
    def stats(self) -> dict[str, dict[str, list[float]]]:
        return self.info["stats"]

    def _open(self, path: Path) -> h5py.File:
        try:
            h = h5py.File(path, "r")
        except Exception as err:
            raise DatasetError(f"shard {path} is corrupt or truncated ({err})") from None
        check_shard_header(h, path)
        return h

    def metadata(self) -> list[dict[str, Any]]:
        """Metadata of every episode, rejected ones included, in index order."""
        out = []
        for p in self.shard_paths:
            with self._open(p) as h:
                out.extend(json.loads(bytes(h["metadata_json"][()]).decode()))
        return out

    def episodes(self, fields: Sequence[str] | None = None) -> Iterator[Episode]:
        """Ok episodes in index order with the named step fields (all by default)."""
        names = [f.name for f in STEP_FIELDS] if fields is None else list(fields)
        for p in self.shard_paths:
            with self._open(p) as h:
                meta = [
                    m
                    for m in json.loads(bytes(h["metadata_json"][()]).decode())
                    if m["status"] == "ok"
                ]
                off = h["episode_offsets"][()]
                try:
                    data = {n: h["steps"][n][()] for n in names}
                except Exception as err:
                    raise DatasetError(f"shard {p} is corrupt ({err})") from None
                if self.verified:
                    _check_finite(p, data, off, meta)
                for i, m in enumerate(meta):
                    yield Episode(m, {n: a[off[i] : off[i + 1]] for n, a in data.items()})


def _last_episode(path: Path) -> int:
    """Largest episode index a shard file holds (-1 if it cannot be read)."""
    try:
        with h5py.File(path, "r") as h:
            return max(json.loads(h.attrs["episode_indices"]), default=-1)
    except Exception:
        return -1


def _check_finite(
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
