"""The dataset store: HDF5 shards (h5py) plus a manifest, versioned and self-describing.

Layout of a dataset directory:
    meta/info.json        manifest: format, schema version, resolved generation config,
                          versions, counts, shard list with SHA-256, normalization stats
    data/shard-000000.h5  episodes [k·S, (k+1)·S) of the dataset, S = episodes_per_shard

A shard holds every step field concatenated over its ok episodes (chunked, compressed),
`episode_offsets` (E_ok+1,) into them, per-episode arrays and each episode's metadata as
JSON (rejected episodes included, with their reason). Shards are written to a temporary
file and renamed, so a shard on disk is complete; an interrupted generation resumes by
skipping the shards that exist and verify. Readers check the format and schema version.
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

from sims.schema import SCHEMA_VERSION, STEP_FIELDS, describe_schema

FORMAT = "drc-dataset"
PHYSICS_VERSION = 2
"""The simulated physics a dataset was made with (its manifest and shards record it).
1 (unrecorded): each backend built its own tool and grip (the inner part of the top face,
mesh-dependent), the tool met the block with a side face, and the solver defaults were not
converged. 2: one tool for every backend (`sims.tool`): the whole top face held, the free
face opposite it meets the block, converged defaults (docs/backends.md)."""
MANIFEST = Path("meta") / "info.json"
STAT_FIELDS_EE = (
    "block_pose_ee",
    "tool_point_ee",
    "tool_force_ee",
    "env_force_ee",
    "gravity_ee",
    "tool_cloud_ee",
    "block_delta_ee",
    "action_ee",
)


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


def shard_name(k: int) -> str:
    return f"shard-{k:06d}.h5"


GENERATION_SECTIONS = ("seed", "tool", "scene", "policy", "camera")
"""Config sections that decide a dataset's contents, besides `sim` (see `config_digest`)."""


def generation_content(config: dict[str, Any]) -> dict[str, Any]:
    """The part of a resolved config (JSON dict) that decides a dataset's contents: the scene,
    tool, policy, camera and seed, the simulator with only its own backend's options, and
    the shard size. Worker counts, paths, executors, other backends' options and the
    learning sections do not change the data, so they do not change the digest."""
    sim = dict(config["sim"])
    backend = sim["backend"]
    for name in ("mujoco", "drake", "warp"):
        if name != backend:
            sim.pop(name, None)
    out = {k: config[k] for k in GENERATION_SECTIONS}
    out["sim"] = sim
    out["episodes_per_shard"] = config["generate"]["episodes_per_shard"]
    out["physics_version"] = PHYSICS_VERSION
    return out


def config_digest(config: dict[str, Any]) -> str:
    """Digest of `generation_content(config)`."""
    content = json.dumps(generation_content(config), sort_keys=True)
    return hashlib.sha256(content.encode()).hexdigest()[:16]


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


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
    """Add one ok episode's in-contact steps to running stats (world and gripper frame)."""
    from sims.frames import ee_frame_labels

    touch = steps["tool_in_contact"]
    ee = ee_frame_labels(steps)
    for f in STEP_FIELDS:
        if f.dtype.startswith("float"):
            stats.setdefault(f.name, RunningStats()).add(steps[f.name][touch])
    for name in STAT_FIELDS_EE:
        arr = ee[name]
        mask = touch[: len(arr)] if len(arr) < len(touch) else touch
        stats.setdefault(name, RunningStats()).add(arr[mask])


def write_shard(path: Path, shard_index: int, digest: str, results: Sequence[Any]) -> dict:
    """Write one shard atomically from EpisodeResults; returns its summary."""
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
    return shard_summary(path)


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
    path = root / MANIFEST
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(info, indent=1))
    os.replace(tmp, path)


def assemble_manifest(root: Path, base: dict[str, Any], num_shards: int) -> dict[str, Any]:
    """Build meta/info.json from the finished shards: counts, checksums, stats."""
    shards, stats = [], {}
    totals = {"episodes": 0, "ok": 0, "rejected": 0, "steps": 0}
    by_kind: dict[str, int] = {}
    for k in range(num_shards):
        path = root / "data" / shard_name(k)
        s = shard_summary(path)
        s["sha256"] = sha256_file(path)
        shards.append(s)
        totals["episodes"] += s["episodes"]
        totals["ok"] += s["ok"]
        totals["rejected"] += s["episodes"] - s["ok"]
        totals["steps"] += s["steps"]
        with h5py.File(path, "r") as h:
            for name, d in json.loads(bytes(h["stats_json"][()]).decode()).items():
                stats.setdefault(name, RunningStats()).merge(d)
            for m in json.loads(bytes(h["metadata_json"][()]).decode()):
                if m["status"] == "ok":
                    key = f"{m['primitive']}/{m['shape']}"
                    by_kind[key] = by_kind.get(key, 0) + 1
    info = {
        "format": FORMAT,
        "schema_version": SCHEMA_VERSION,
        "physics_version": PHYSICS_VERSION,
        **base,
        "counts": {**totals, "ok_by_primitive_shape": dict(sorted(by_kind.items()))},
        "schema": describe_schema(),
        "stats": {
            k: {kk: vv for kk, vv in v.to_dict().items() if kk not in ("sum", "sumsq")}
            for k, v in stats.items()
        },
        "shards": shards,
    }
    write_manifest(root, info)
    return info


@dataclass
class Episode:
    """One ok episode read back: metadata dict and step arrays (schema fields)."""

    metadata: dict[str, Any]
    steps: dict[str, np.ndarray]


class Dataset:
    """Read a finished dataset directory; checks format, schema version and (optionally)
    checksums. Iterate episodes with `episodes()`; `info` is the manifest."""

    def __init__(self, root: str | Path, verify: bool = False):
        self.root = Path(root)
        path = self.root / MANIFEST
        if not path.is_file():
            raise DatasetError(
                f"{self.root} has no {MANIFEST}: not a drc dataset, or its generation has not "
                "finished (run `drc generate` with the same config and --out to resume)"
            )
        try:
            self.info = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise DatasetError(f"{path} is not valid JSON ({err})") from None
        if self.info.get("format") != FORMAT:
            raise DatasetError(
                f"{self.root} is not a drc dataset (format {self.info.get('format')!r})"
            )
        if self.info.get("schema_version") != SCHEMA_VERSION:
            raise DatasetError(
                f"{self.root} has schema version {self.info.get('schema_version')}, this drc "
                f"reads {SCHEMA_VERSION}: regenerate it with `drc generate`"
            )
        check_physics_version(self.info.get("physics_version"), self.root)
        self.shard_paths = [self.root / "data" / s["file"] for s in self.info["shards"]]
        if verify:
            self.verify()

    def verify(self) -> None:
        """Recompute every shard's SHA-256 against the manifest."""
        for s, p in zip(self.info["shards"], self.shard_paths, strict=True):
            if not p.is_file():
                raise DatasetError(f"shard {p} listed in the manifest is missing")
            if sha256_file(p) != s["sha256"]:
                raise DatasetError(
                    f"shard {p} does not match its checksum: it changed since written"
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
                for i, m in enumerate(meta):
                    yield Episode(m, {n: a[off[i] : off[i + 1]] for n, a in data.items()})
