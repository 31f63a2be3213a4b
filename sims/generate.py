"""The generation driver: episodes → shards → manifest, with worker processes, resume and a
progress bar. Shard k always holds episodes [k·S, (k+1)·S) and episode i is fully decided by
(config, i), so the output is the same whatever the worker count or interruptions."""

from __future__ import annotations

import json
import multiprocessing as mp
import platform
import time
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from sims.config import GenerationConfig
from sims.episode import EpisodeResult, run_batch
from sims.store import (
    MANIFEST,
    PHYSICS_VERSION,
    DatasetError,
    assemble_manifest,
    check_physics_version,
    config_digest,
    shard_name,
    shard_summary,
    write_shard,
)

_WORKER: dict[str, Any] = {}


def _assign_device(devices: Any) -> None:
    """Pool initializer: this worker process takes the next device from the queue."""
    _WORKER["device"] = devices.get()


def _worker_backend(cfg: GenerationConfig):
    """One backend and camera per process, built on first use (on this worker's device)."""
    from sims.backends.base import make_backend
    from sims.camera import Camera

    if "device" in _WORKER:
        cfg = cfg.model_copy(
            update={"sim": cfg.sim.model_copy(update={"device": _WORKER["device"]})}
        )
    key = cfg.model_dump_json()
    if _WORKER.get("key") != key:
        if "backend" in _WORKER:
            _WORKER["backend"].close()
        _WORKER.update(key=key, backend=make_backend(cfg), camera=Camera(cfg.camera))
    return _WORKER["backend"], _WORKER["camera"]


def shard_episode_range(cfg: GenerationConfig, k: int) -> range:
    s = cfg.generate.episodes_per_shard
    return range(k * s, min((k + 1) * s, cfg.generate.episodes))


def generate_shard(cfg: GenerationConfig, k: int, root: str) -> dict[str, Any]:
    """Simulate shard k's episodes in batches of the backend's world count and write it."""
    from sims.scene import sample_episode

    backend, camera = _worker_backend(cfg)
    specs = [sample_episode(cfg, i) for i in shard_episode_range(cfg, k)]
    results: list[EpisodeResult] = []
    b = backend.max_worlds
    for j in range(0, len(specs), b):
        results.extend(run_batch(backend, specs[j : j + b], camera, cfg))
    digest = config_digest(cfg.model_dump(mode="json"))
    return write_shard(Path(root) / "data" / shard_name(k), k, digest, results)


def _finished_shards(root: Path, cfg: GenerationConfig, num_shards: int) -> set[int]:
    """Shards already on disk that are complete and were made with this config."""
    import h5py

    digest = config_digest(cfg.model_dump(mode="json"))
    for stale in (root / "data").glob("*.h5.tmp"):
        stale.unlink()  # a write killed before its rename
    done = set()
    for k in range(num_shards):
        path = root / "data" / shard_name(k)
        if not path.exists():
            continue
        try:
            with h5py.File(path, "r") as h:
                physics = h.attrs.get("physics_version")
        except OSError:
            physics = PHYSICS_VERSION  # unreadable: treated as corrupt below
        check_physics_version(physics, path)  # old physics is refused, never overwritten
        try:
            shard_summary(path)
            with h5py.File(path, "r") as h:
                theirs = h.attrs["config_digest"]
                indices = json.loads(h.attrs["episode_indices"])
        except DatasetError:
            path.unlink()  # incomplete or corrupt: made again below
            continue
        if indices != list(shard_episode_range(cfg, k)):
            path.unlink()  # the last shard of a run with fewer episodes: extended below
            continue
        if theirs != digest:
            raise DatasetError(
                f"{root} holds shards made with another config (digest {theirs} ≠ {digest}); "
                "use another --out, or delete that directory to start over"
            )
        done.add(k)
    return done


def generate(cfg: GenerationConfig, progress: bool = True) -> dict[str, Any]:
    """Generate (or resume) the dataset at `cfg.generate.out`; returns the manifest."""
    from sims.backends.base import backend_class

    root = Path(cfg.generate.out)
    g = cfg.generate
    num_shards = -(-g.episodes // g.episodes_per_shard)
    todo = sorted(set(range(num_shards)) - _finished_shards(root, cfg, num_shards))
    (root / "data").mkdir(parents=True, exist_ok=True)
    cls = backend_class(cfg.sim.backend)
    started = time.perf_counter()
    n_todo = sum(len(shard_episode_range(cfg, k)) for k in todo)
    bar = tqdm(
        total=g.episodes,
        initial=g.episodes - n_todo,
        unit="ep",
        disable=not progress,
        desc=f"generate[{cfg.sim.backend}]",
        dynamic_ncols=True,
    )
    runner = _run_ray if g.executor == "ray" else _run_local
    steps = 0
    for summary in runner(cfg, todo, root):
        steps += summary["steps"]
        bar.update(summary["episodes"])
        bar.set_postfix(steps=steps)
    bar.close()
    elapsed = time.perf_counter() - started
    resolved = cfg.model_dump(mode="json", include=set(GenerationConfig.model_fields))
    base = {
        "drc_version": _drc_version(),
        "backend": cfg.sim.backend,
        "backend_versions": cls.versions(),
        "backend_settings": _backend_settings(cfg),
        "config": resolved,
        "config_digest": config_digest(resolved),
        "seed": cfg.seed,
        "platform": {
            "python": platform.python_version(),
            "machine": platform.machine(),
            "numpy": np.__version__,
        },
        "last_run": {"seconds": elapsed, "shards_written": len(todo), "steps_written": steps},
    }
    info = assemble_manifest(root, base, num_shards)
    (root / "meta" / "config.json").write_text(json.dumps(base["config"], indent=1))
    return info


def _run_local(cfg: GenerationConfig, todo: list[int], root: Path) -> Iterator[dict[str, Any]]:
    """Shards in this process (one worker) or a process pool; yields shard summaries."""
    devices = cfg.generate.devices
    workers = len(devices) if devices else cfg.generate.workers
    if not devices and (workers == 1 or len(todo) <= 1):
        for k in todo:
            yield generate_shard(cfg, k, str(root))
        return
    ctx = mp.get_context("spawn")
    init: dict[str, Any] = {}
    if devices:
        queue = ctx.Manager().Queue()
        for d in devices:
            queue.put(d)
        init = {"initializer": _assign_device, "initargs": (queue,)}
    with ProcessPoolExecutor(min(workers, len(todo)), mp_context=ctx, **init) as pool:
        pending = {pool.submit(generate_shard, cfg, k, str(root)) for k in todo}
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                yield fut.result()


def _run_ray(cfg: GenerationConfig, todo: list[int], root: Path) -> Iterator[dict[str, Any]]:
    """Shards as Ray tasks. Each task writes its shard atomically into `root`, which must be
    visible to every node; a task whose worker dies is retried (`generate.task_retries`), and
    since a shard's content depends only on (config, k), a retry rewrites the same file."""
    try:
        import ray
    except ImportError as err:
        raise ImportError("generate.executor = 'ray' needs Ray: pip install 'drc[ray]'") from err
    g = cfg.generate
    started_here = not ray.is_initialized()
    if started_here:
        if g.ray_address:
            ray.init(address=g.ray_address, log_to_driver=False)
        else:
            ray.init(num_cpus=g.workers, include_dashboard=False, log_to_driver=False)
    task = ray.remote(num_cpus=1, max_retries=g.task_retries)(generate_shard)
    try:
        pending = [task.remote(cfg, k, str(root.resolve())) for k in todo]
        while pending:
            finished, pending = ray.wait(pending, num_returns=1)
            for ref in finished:
                yield ray.get(ref)
    finally:
        if started_here:
            ray.shutdown()


def _backend_settings(cfg: GenerationConfig) -> dict[str, Any]:
    backend, _ = _worker_backend(cfg)
    return backend.settings()


def _drc_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("drc")
    except PackageNotFoundError:
        return "0+unknown"


def manifest_path(root: str | Path) -> Path:
    return Path(root) / MANIFEST
