"""What a resumed `drc generate` keeps of a dataset directory: the shards on disk that are
complete, of this config, hold this run's episodes and match the SHA-256 recorded when they
were written. Each is checked before anything inside it is parsed: a file that is not a
regular one inside the dataset is never opened, one that does not match its recorded
SHA-256 is not parsed; both are regenerated, and said so. Shards of another config or of
other physics are refused, never overwritten; a run that would drop finished episodes is
refused unless it truncates deliberately. Run by the directory's lock holder only."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from sims.config import GenerationConfig
from sims.diskio import UnsafeFile, check_regular
from sims.shard import episode_indices, open_shard, read_attr
from sims.store import (
    MANIFEST,
    PHYSICS_VERSION,
    ChecksumRecord,
    DatasetError,
    check_physics_version,
    config_digest,
    digest_matches,
    read_manifest,
    shard_files,
    shard_name,
    shard_summary,
)


def shard_episode_range(cfg: GenerationConfig, k: int) -> range:
    """Episode indices of shard k: [first + k·S, first + min((k + 1)·S, N))."""
    g = cfg.generate
    s, first = g.episodes_per_shard, g.first_episode
    return range(first + k * s, first + min((k + 1) * s, g.episodes))


def _span(indices: list[int]) -> str:
    return f"{indices[0]}–{indices[-1]}" if indices else "none"


def _previous_manifest_sha(root: Path, config: dict[str, Any]) -> dict[str, str]:
    """SHA-256 by shard file from an existing manifest of the same config (else empty)."""
    if not (root / MANIFEST).exists():
        return {}
    try:
        info = read_manifest(root)
    except DatasetError:
        return {}
    if not digest_matches(info.get("config_digest"), config):
        return {}
    return {s["file"]: s["sha256"] for s in info["shards"]}


Header = tuple[str, list[int]] | str
"""A shard on disk as a resume sees it: (config digest, episode indices), or why it is
unusable (not a regular file, a checksum mismatch, corrupt, unfinished)."""


def _shard_header(path: Path, root: Path) -> Header:
    """(config digest, episode indices) of a shard file, read within the limits of
    `sims.shard`; or why it is unusable. A shard of other physics is refused: it is never
    overwritten."""
    import h5py

    try:
        with h5py.File(path, "r") as h:
            physics = read_attr(h, "physics_version", path)
    except DatasetError as err:
        return str(err)
    except OSError:
        physics = PHYSICS_VERSION  # unreadable: treated as corrupt below
    check_physics_version(physics, path)
    try:
        shard_summary(path, root)
        with open_shard(path, root) as h:
            return str(read_attr(h, "config_digest", path)), episode_indices(h, path)
    except (DatasetError, KeyError, ValueError, OSError) as err:
        return str(err)


def _shard_headers(
    root: Path, record: ChecksumRecord, manifest_sha: dict[str, str]
) -> dict[int, tuple[Header, bool]]:
    """Per shard file on disk: its header and whether it matches a recorded SHA-256. A file
    that is not a regular one inside the dataset is not opened; one whose recorded SHA-256
    it does not match is not parsed (it is not what was written)."""
    headers: dict[int, tuple[Header, bool]] = {}
    for k, path in shard_files(root).items():
        expected = record.sha256(path.name) or manifest_sha.get(path.name)
        try:
            check_regular(path, root, "shard")
            matched = expected is not None and record.matches(path, expected)
        except (UnsafeFile, DatasetError) as err:
            headers[k] = (str(err), False)
            continue
        if expected is not None and not matched:
            why = "it does not match the SHA-256 recorded when it was written: corrupt or changed"
            headers[k] = (why, False)
            continue
        headers[k] = (_shard_header(path, root), matched)
    return headers


def _check_same_config(root: Path, cfg: GenerationConfig, headers: dict[int, Header]) -> None:
    """Refuse a directory holding shards of another config or another first episode."""
    config = cfg.model_dump(mode="json")
    for k, head in headers.items():
        if isinstance(head, tuple) and not digest_matches(head[0], config):
            raise DatasetError(
                f"{root} holds shards made with another config ({shard_name(k)}: digest "
                f"{head[0]} ≠ {config_digest(config)}): their data differ from this config's (a "
                f"finished dataset's config is in {root / 'meta' / 'config.json'}); use another "
                "--out, or delete that directory to start over"
            )
    first = cfg.generate.first_episode
    starts = {h[1][0] for k, h in headers.items() if k == 0 and isinstance(h, tuple) and h[1]}
    if starts and starts != {first}:
        raise DatasetError(
            f"{root} starts at episode {starts.pop()}, but generate.first_episode = {first}: "
            "resuming would replace its episodes; keep its first_episode, or use another --out"
        )


def _truncate(
    root: Path,
    cfg: GenerationConfig,
    num_shards: int,
    headers: dict[int, Header],
    record: ChecksumRecord,
    truncate: bool,
    log: Callable[[str], None],
) -> None:
    """Refuse a run that would drop finished episodes, unless `truncate`: then delete the
    shards beyond this run's."""
    g = cfg.generate
    first = g.first_episode
    held = [
        max(head[1], default=first + k * g.episodes_per_shard) + 1 - first
        if isinstance(head, tuple)
        else k * g.episodes_per_shard + 1
        for k, head in headers.items()
    ]
    existing = max(held, default=0)
    if existing <= g.episodes:
        return
    beyond = [shard_name(k) for k in headers if k >= num_shards]
    if not truncate:
        raise DatasetError(
            f"{root} holds {existing} finished episodes and generate.episodes (--episodes) "
            f"asks for {g.episodes}: finished episodes are never dropped silently. Keep them "
            f"with --episodes {existing} or more; write the smaller dataset to another --out; "
            f"or truncate this one deliberately to its first {g.episodes} episodes with "
            f"--truncate (drops {', '.join(beyond) or 'part of the last shard'})"
        )
    for k in [k for k in headers if k >= num_shards]:
        log(f"--truncate: deleting {shard_name(k)} (episodes beyond {g.episodes})")
        (root / "data" / shard_name(k)).unlink()
        record.drop(shard_name(k))


def finished_shards(
    root: Path,
    cfg: GenerationConfig,
    num_shards: int,
    record: ChecksumRecord,
    truncate: bool,
    log: Callable[[str], None],
) -> set[int]:
    """Shards already on disk that are complete, made with this config, hold this run's
    episodes and match the SHA-256 recorded when they were written (checked before they are
    parsed). Refuses shards of another config and a run that would drop finished episodes
    (unless `truncate`). Called by the lock holder only: it removes temporary files left by
    writes killed before their rename."""
    for stale in (root / "data").glob("*.tmp"):
        stale.unlink()
    manifest_sha = _previous_manifest_sha(root, cfg.model_dump(mode="json"))
    checked = _shard_headers(root, record, manifest_sha)
    headers = {k: head for k, (head, _) in checked.items()}
    _check_same_config(root, cfg, headers)
    _truncate(root, cfg, num_shards, headers, record, truncate, log)
    done = set()
    for k in range(num_shards):
        name = shard_name(k)
        if k not in checked:
            record.drop(name)
            continue
        head, matched = checked[k]
        wanted = list(shard_episode_range(cfg, k))
        if isinstance(head, str):
            log(f"{name} is unusable ({head}): regenerating it")
        elif head[1] != wanted:
            log(f"{name} holds episodes {_span(head[1])}: regenerating it with {_span(wanted)}")
        elif not matched:
            log(f"{name} has no recorded checksum to verify it against: regenerating it")
        else:
            done.add(k)
            continue
        record.drop(name)
    record.save(required=True)
    return done
