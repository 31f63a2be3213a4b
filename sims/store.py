"""The dataset store: HDF5 shards (h5py) plus a manifest, versioned and self-describing.

Layout of a dataset directory:
    meta/info.json        manifest: format, schema version, resolved generation config,
                          versions, counts, shard list with SHA-256, statistics of the
                          float fields over in-contact steps
    meta/checksums.json   each shard's SHA-256 as computed when it was written, with the
                          file's stat at its last verification (a cache: see ChecksumRecord)
    data/shard-000000.h5  episodes [F + k·S, F + (k+1)·S) of the dataset, S = episodes_per_shard,
                          F = generate.first_episode (0 unless a dataset starts later)
    .drc-lock             the writer's exclusive lock or the readers' shared one (fcntl.flock)
                          and who holds it; .drc-readers/ names the readers (`sims.lock`)

A shard (`sims.shard`) is written whole to a temporary file and renamed, so a shard on disk is
complete; an interrupted generation resumes by skipping the shards that exist and match
their recorded checksum. One writer at a time holds the directory's lock, and none while a
verifying reader reads it. Readers check the format and schema version and, unless told not
to, the checksums (before anything inside a shard is parsed), the shard set, that each shard
they open is the file they verified, and the finiteness of what they read. Whatever they
read is bounded first: only regular files inside the dataset, JSON within size and depth
limits, declared array shapes and dtypes against the manifest's counts and the schema.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from sims.config import BACKENDS
from sims.diskio import UnsafeFile, open_regular, read_blocks, read_json
from sims.jsonio import write_json
from sims.lock import LOCK_NAME, DatasetError, DatasetLock, ReaderLock, writer_of
from sims.schema import SCHEMA_VERSION, STEP_FIELDS, describe_schema
from sims.shard import (
    FORMAT,
    PHYSICS_VERSION,
    SHARD_PATTERN,
    STAT_FIELDS,
    RunningStats,
    check_finite,
    check_physics_version,
    check_step_fields,
    episode_stats,
    last_episode,
    open_shard,
    read_json_dataset,
    read_metadata,
    read_offsets,
    shard_name,
    shard_summary,
    write_shard,
)

__all__ = [
    "FORMAT",
    "LOCK_NAME",
    "PHYSICS_VERSION",
    "STAT_FIELDS",
    "DatasetError",
    "DatasetLock",
    "RunningStats",
    "check_physics_version",
    "episode_stats",
    "shard_name",
    "shard_summary",
    "write_shard",
    "writer_of",
]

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
MAX_MANIFEST_BYTES = 256 << 20
"""Largest meta/info.json or meta/checksums.json read (B): ~300 B per shard, so a million
shards fit."""
MAX_STATS_BYTES = 1 << 20
"""Largest `stats_json` of a shard (B); drc writes ~4 kB."""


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


def sha256_file(path: Path, root: Path | None = None) -> str:
    """SHA-256 of regular file `path` (inside `root`, if given); the bytes its size said when
    it was opened (a FIFO, a device or a symlink out of `root` is refused, not read)."""
    return _hash_regular(path, root)[1]


def _hash_regular(path: Path, root: Path | None) -> tuple[list[int], str]:
    """(stat key, SHA-256) of one open of regular file `path`."""
    try:
        fd, st = open_regular(path, root, "shard")
    except UnsafeFile as err:
        raise DatasetError(str(err)) from None
    try:
        h = hashlib.sha256()
        shrank = f"shard {path} shrank while it was hashed (being written?)"
        for block in read_blocks(fd, st.st_size, shrank):
            h.update(block)
        return _key(st), h.hexdigest()
    except UnsafeFile as err:
        raise DatasetError(str(err)) from None
    finally:
        os.close(fd)


def _key(st: os.stat_result) -> list[int]:
    return [st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino]


def stat_key(path: Path) -> list[int]:
    """(size B, mtime ns, ctime ns, inode) of a file: any write, copy or replacement changes
    it, and ctime cannot be set back by hand."""
    return _key(Path(path).stat())


def _stat_entry(value: Any) -> list[int] | None:
    ok = isinstance(value, list) and len(value) == 4 and all(type(v) is int for v in value)
    return value if ok else None


class ChecksumRecord:
    """`meta/checksums.json`: per shard file, the SHA-256 the writer computed right after
    writing it, and the file's `stat_key` when that hash was last confirmed. A shard whose
    stat is unchanged is not hashed again, so verifying a dataset costs one hash per shard
    per change. Saving is best effort for readers (a read-only dataset stays readable). A
    record that is not one (damaged, hostile, too large or deep) is ignored: every shard is
    then hashed."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.path = self.root / CHECKSUMS
        self.entries: dict[str, dict[str, Any]] = {}
        self.dirty = False
        try:
            data = read_json(self.path, MAX_MANIFEST_BYTES, self.root, "checksum record")
        except (OSError, ValueError):
            return
        shards = data.get("shards") if isinstance(data, dict) else None
        if data.get("format") == CHECKSUMS_FORMAT and isinstance(shards, dict):
            for name, e in shards.items():
                if isinstance(e, dict) and isinstance(e.get("sha256"), str):
                    self.entries[name] = {"sha256": e["sha256"], "stat": _stat_entry(e.get("stat"))}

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

    def verified_key(self, path: Path, expected: str) -> list[int] | None:
        """The `stat_key` of shard `path` if it has SHA-256 `expected` (None if not). It is
        hashed unless its stat is the one recorded with that same hash; only a regular file
        inside the dataset is read."""
        try:
            fd, st = open_regular(path, self.root, "shard")
        except UnsafeFile as err:
            raise DatasetError(str(err)) from None
        os.close(fd)
        e = self.entries.get(path.name)
        if e and e["sha256"] == expected and e["stat"] == _key(st):
            return _key(st)
        key, digest = _hash_regular(path, self.root)
        if digest != expected:
            return None
        self.add(path.name, expected, key)
        return key

    def matches(self, path: Path, expected: str) -> bool:
        """Whether file `path` has SHA-256 `expected` (see `verified_key`)."""
        return self.verified_key(path, expected) is not None

    def save(self, required: bool = False) -> None:
        """Write the record atomically; `required=False` ignores an unwritable directory."""
        if not self.dirty:
            return
        data = {"format": CHECKSUMS_FORMAT, "shards": dict(sorted(self.entries.items()))}
        try:
            write_json(self.path, data)
            self.dirty = False
        except (OSError, RuntimeError):
            if required:
                raise


def write_manifest(root: Path, info: dict[str, Any]) -> None:
    """Write `root/meta/info.json` atomically."""
    write_json(root / MANIFEST, info)


def _merge_shard(path: Path, stats: dict[str, RunningStats], by_kind: dict[str, int]) -> None:
    """Add one shard's statistics and ok episodes per primitive/shape."""
    with open_shard(path) as h:
        shard_stats = read_json_dataset(h, "stats_json", path, MAX_STATS_BYTES)
        for name, d in shard_stats.items():
            if name in STAT_FIELDS:  # shards of older drc versions hold more
                stats.setdefault(name, RunningStats()).merge(d)
        for m in read_metadata(h, path):
            if m["status"] == "ok":
                key = f"{m['primitive']}/{m['shape']}"
                by_kind[key] = by_kind.get(key, 0) + 1


def assemble_manifest(
    root: Path,
    base: dict[str, Any],
    num_shards: int,
    record: ChecksumRecord | None = None,
    lock: DatasetLock | None = None,
) -> dict[str, Any]:
    """Build meta/info.json from the finished shards: counts, checksums, stats.

    `record`: the SHA-256 of each shard as computed when it was written (the generation
    driver's); every shard must still match it, and is checked before it is parsed. Without
    one, the shards are hashed now (a writer that has just written them) and
    meta/checksums.json is started from that. `lock`: the writer's lock, checked before the
    record and the manifest are written."""
    own = record is None
    record = ChecksumRecord(root) if own else record
    shards, stats = [], {}
    totals = {"episodes": 0, "ok": 0, "rejected": 0, "steps": 0}
    by_kind: dict[str, int] = {}
    for k in range(num_shards):
        path = root / "data" / shard_name(k)
        if own:
            record.add(path.name, sha256_file(path, root), stat_key(path))
        expected = record.sha256(path.name)
        if expected is None or not record.matches(path, expected):
            raise DatasetError(
                f"shard {path} changed after it was written (its SHA-256 is not the one "
                f"recorded in {root / CHECKSUMS}); run `drc generate` again with the same "
                "config and --out to regenerate it"
            )
        s = shard_summary(path, root)
        s["sha256"] = expected
        shards.append(s)
        totals["episodes"] += s["episodes"]
        totals["ok"] += s["ok"]
        totals["rejected"] += s["episodes"] - s["ok"]
        totals["steps"] += s["steps"]
        _merge_shard(path, stats, by_kind)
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
    if lock is not None:
        lock.check()
    record.save(required=True)
    if lock is not None:
        lock.check()
    write_manifest(root, info)
    return info


@dataclass
class Episode:
    """One ok episode read back: metadata dict and step arrays (schema fields)."""

    metadata: dict[str, Any]
    steps: dict[str, np.ndarray]


MANIFEST_KEYS = {"shards": list, "counts": dict, "stats": dict, "config": dict}
"""Manifest entries every reader relies on, with their JSON types."""
SHARD_COUNTS = ("episodes", "ok", "steps")
"""Counts a manifest's shard entry may hold (integers when present)."""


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
    if not path.exists():
        raise DatasetError(
            f"{root} has no {MANIFEST}: not a drc dataset, or its generation has not "
            "finished (run `drc generate` with the same config and --out to resume)"
        )
    try:
        info = read_json(path, MAX_MANIFEST_BYTES, root, "manifest")
    except UnsafeFile as err:
        raise DatasetError(str(err)) from None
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
        _check_shard_entry(sh, i, path, rebuild)
    return info


def _check_shard_entry(sh: Any, i: int, path: Path, rebuild: str) -> None:
    if not (
        isinstance(sh, dict)
        and isinstance(sh.get("file"), str)
        and isinstance(sh.get("sha256"), str)
    ):
        raise DatasetError(
            f"{path}: `shards[{i}]` lacks its `file` or `sha256`: the manifest is damaged; "
            f"{rebuild}"
        )
    if not SHARD_PATTERN.fullmatch(sh["file"]):
        raise DatasetError(
            f"{path}: `shards[{i}].file` = {sh['file'][:80]!r} is not a shard name "
            "(shard-NNNNNN.h5 in data/): the manifest is damaged; " + rebuild
        )
    for key in SHARD_COUNTS:
        if key in sh and not (type(sh[key]) is int and sh[key] >= 0):
            raise DatasetError(
                f"{path}: `shards[{i}].{key}` = {sh[key]!r} is not a count (an integer ≥ 0): "
                f"the manifest is damaged; {rebuild}"
            )


class Dataset:
    """Read a finished dataset directory; checks format and schema version and, with
    `verify` (the default), holds the directory's shared lock while open (no writer can
    change it; one that holds it is refused here), checks that its shard files are the ones
    the manifest lists, that each matches its SHA-256 (hashed once per change, see
    ChecksumRecord) before it is parsed, that each shard opened later is still the file
    verified, and that every float label read is finite. Whatever the verification, only
    regular files inside the dataset are read, and every array's declared shape and dtype
    is checked before it is read. Iterate episodes with `episodes()`; `info` is the
    manifest; `close()` (or leaving a `with` block) releases the lock."""

    def __init__(self, root: str | Path, verify: bool = True):
        self.root = Path(root)
        self.verified = verify
        self._reader = ReaderLock(self.root) if verify else None
        self._identity: dict[str, list[int]] = {}
        try:
            self.info = read_manifest(self.root)
            self.shard_paths = [self.root / "data" / s["file"] for s in self.info["shards"]]
            if verify:
                self.verify()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Release the shared lock (writers may change the dataset again)."""
        if self._reader is not None:
            self._reader.release()

    def __enter__(self) -> Dataset:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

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
        any shard whose SHA-256 differs from the manifest's; remember each shard's identity
        (stat), which every later open must match."""
        self.check_no_writer()
        listed = [p.name for p in self.shard_paths]
        on_disk = {p.name: p for p in shard_files(self.root).values()}
        for p in self.shard_paths:
            if p.name not in on_disk:
                raise DatasetError(f"shard {p} listed in the manifest is missing")
        extra = sorted(set(on_disk) - set(listed))
        if extra:
            last = max((last_episode(on_disk[n]) for n in on_disk), default=-1)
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
                key = record.verified_key(p, s["sha256"])
                if key is None:
                    raise DatasetError(
                        f"shard {p} does not match its checksum in {self.root / MANIFEST}: it "
                        "changed since written (corrupt or edited); run `drc generate` with the "
                        "same config and --out to verify and regenerate it"
                    )
                self._identity[p.name] = key
        finally:
            record.save()

    def check_counts(self) -> None:
        """Refuse a manifest whose counts differ from what its shards hold."""
        actual = {"episodes": 0, "ok": 0, "rejected": 0, "steps": 0}
        for s, p in zip(self.info["shards"], self.shard_paths, strict=True):
            got = shard_summary(p, self.root)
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
        """Open a shard; when verified, refuse one that is not the file verified (a writer
        replaced or changed it since)."""
        h = open_shard(path, self.root)
        if self.verified:
            try:
                now = _key(os.fstat(h.id.get_vfd_handle()))
            except Exception:
                now = None
            if now != self._identity.get(path.name):
                h.close()
                raise DatasetError(
                    f"shard {path} changed after this reader verified it (a writer replaced "
                    f"or edited it meanwhile; {writer_of(self.root) or 'no writer holds it now'}"
                    "): nothing was read from it; run the command again"
                )
        return h

    def _shard_meta(self, h: h5py.File, s: dict[str, Any], p: Path) -> list[dict[str, Any]]:
        meta = read_metadata(h, p)
        if self.verified and "episodes" in s and s["episodes"] != len(meta):
            raise DatasetError(
                f"{self.root / MANIFEST} says shard {p.name} holds episodes = {s['episodes']}, "
                f"the shard holds {len(meta)}: the manifest is stale or was edited"
            )
        return meta

    def metadata(self) -> list[dict[str, Any]]:
        """Metadata of every episode, rejected ones included, in index order."""
        out = []
        for s, p in zip(self.info["shards"], self.shard_paths, strict=True):
            with self._open(p) as h:
                out.extend(self._shard_meta(h, s, p))
        return out

    def episodes(self, fields: Sequence[str] | None = None) -> Iterator[Episode]:
        """Ok episodes in index order with the named step fields (all by default)."""
        names = [f.name for f in STEP_FIELDS] if fields is None else list(fields)
        for s, p in zip(self.info["shards"], self.shard_paths, strict=True):
            with self._open(p) as h:
                meta = [m for m in self._shard_meta(h, s, p) if m["status"] == "ok"]
                off = read_offsets(h, p, len(meta))
                steps = int(off[-1])
                if self.verified and "steps" in s and s["steps"] != steps:
                    raise DatasetError(
                        f"{self.root / MANIFEST} says shard {p.name} holds steps = "
                        f"{s['steps']}, the shard holds {steps}: the manifest is stale or was "
                        "edited"
                    )
                check_step_fields(h, p, names, steps)
                try:
                    data = {n: h["steps"][n][()] for n in names}
                except Exception as err:
                    raise DatasetError(f"shard {p} is corrupt ({err})") from None
                if self.verified:
                    check_finite(p, data, off, meta)
                for i, m in enumerate(meta):
                    yield Episode(m, {n: a[off[i] : off[i + 1]] for n, a in data.items()})
