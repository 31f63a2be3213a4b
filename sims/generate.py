"""The generation driver: episodes → shards → manifest, with worker processes, resume and a
progress bar. Shard k always holds episodes [k·S, (k+1)·S) and episode i is fully decided by
(config, i), so the output is the same whatever the worker count or interruptions.

One writer at a time: `generate` holds the directory's lock (`sims.store.DatasetLock`) from
before it looks at the directory until the manifest is written. A resume keeps a finished
shard only if it matches the SHA-256 recorded when it was written; it regenerates any other,
saying which, and refuses to drop finished episodes unless asked to truncate."""

from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import platform
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from sims.config import GenerationConfig
from sims.episode import EpisodeResult, run_batch
from sims.jsonio import write_json
from sims.store import (
    MANIFEST,
    PHYSICS_VERSION,
    ChecksumRecord,
    DatasetError,
    DatasetLock,
    assemble_manifest,
    check_physics_version,
    config_digest,
    digest_matches,
    read_manifest,
    shard_files,
    shard_name,
    shard_summary,
    write_shard,
)

_WORKER: dict[str, Any] = {}


class GenerationInterrupted(KeyboardInterrupt):
    """Ctrl-C (SIGINT) during `generate`: the finished shards are kept and a rerun resumes."""

    def __init__(self, root: Path, finished: int, total: int):
        super().__init__(root, finished, total)
        self.root, self.finished, self.total = root, finished, total

    def __str__(self) -> str:
        return (
            f"interrupted: {self.finished} of {self.total} shards of {self.root} are finished "
            "and kept; run the same command again to resume"
        )


@contextlib.contextmanager
def _workers_born_ignoring_sigint() -> Iterator[None]:
    """Ignore SIGINT while the pool spawns its workers (ProcessPoolExecutor starts them in
    `submit`): an ignored signal stays ignored across exec, so a Ctrl-C sent to the process
    group while a worker is still importing cannot kill it half-started (which can leave the
    pool unable to shut down); the parent's own handler is back before any shard runs."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


_POLL_S = 0.2  # s: how often a pool's parent looks for a Ctrl-C while waiting for shards


class _SigintAtSafePoints:
    """Ctrl-C while a process pool runs, raised as KeyboardInterrupt only where no lock of
    `concurrent.futures` is held. A KeyboardInterrupt inside `wait()` or `Future.result()`
    can leave a future's lock taken by the main thread; the pool's manager thread then blocks
    on it for ever and the interpreter hangs at exit, joining that thread. So SIGINT only
    sets a flag, which `check()` raises at safe points, except inside `interruptible()`
    (simulation in this process), where it is raised at once. Outside the main thread it
    does nothing (a signal only reaches the main thread)."""

    def __init__(self) -> None:
        self.pending = False
        self.immediate = False
        self._previous: Any = None

    def __enter__(self) -> _SigintAtSafePoints:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None

    def _handle(self, signum: int, frame: Any) -> None:
        if self.immediate:
            raise KeyboardInterrupt
        self.pending = True

    def check(self) -> None:
        if self.pending:
            raise KeyboardInterrupt

    def results(self, futures: set) -> Iterator[Any]:
        """The futures' results as they finish, looking for a Ctrl-C every `_POLL_S`."""
        pending = set(futures)
        while pending:
            finished, pending = wait(pending, timeout=_POLL_S, return_when=FIRST_COMPLETED)
            self.check()
            for fut in finished:
                yield fut.result()
                self.check()

    @contextlib.contextmanager
    def interruptible(self) -> Iterator[None]:
        self.check()
        self.immediate = True
        try:
            yield
        finally:
            self.immediate = False


def _init_worker(devices: Any = None) -> None:
    """Pool initializer: leave Ctrl-C to the parent (which stops the pool), and take the
    next device from the queue, if any."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if devices is not None:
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
    """Episode indices of shard k: [first + k·S, first + min((k + 1)·S, N))."""
    g = cfg.generate
    s, first = g.episodes_per_shard, g.first_episode
    return range(first + k * s, first + min((k + 1) * s, g.episodes))


def generate_shard(cfg: GenerationConfig, k: int, root: str) -> dict[str, Any]:
    """Simulate shard k's episodes in batches of the backend's world count and write it."""
    from sims.scene import sample_episode

    backend, camera = _worker_backend(cfg)
    specs = [sample_episode(cfg, i) for i in shard_episode_range(cfg, k)]
    results: list[EpisodeResult] = []
    b = len(specs) if backend.refills else backend.max_worlds
    for j in range(0, len(specs), b):
        results.extend(run_batch(backend, specs[j : j + b], camera, cfg))
    digest = config_digest(cfg.model_dump(mode="json"))
    return write_shard(Path(root) / "data" / shard_name(k), k, digest, results)


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr)


def _span(indices: list[int]) -> str:
    return f"{indices[0]}–{indices[-1]}" if indices else "none"


def _previous_manifest_sha(root: Path, config: dict[str, Any]) -> dict[str, str]:
    """SHA-256 by shard file from an existing manifest of the same config (else empty)."""
    if not (root / MANIFEST).is_file():
        return {}
    try:
        info = read_manifest(root)
    except DatasetError:
        return {}
    if not digest_matches(info.get("config_digest"), config):
        return {}
    return {s["file"]: s["sha256"] for s in info["shards"]}


def _shard_headers(root: Path) -> dict[int, tuple[str, list[int]] | str]:
    """Per shard file on disk: (config digest, episode indices), or why it is unusable
    (corrupt, unfinished). A shard of other physics is refused: it is never overwritten."""
    import h5py

    headers: dict[int, tuple[str, list[int]] | str] = {}
    for k, path in shard_files(root).items():
        try:
            with h5py.File(path, "r") as h:
                physics = h.attrs.get("physics_version")
        except OSError:
            physics = PHYSICS_VERSION  # unreadable: treated as corrupt below
        check_physics_version(physics, path)
        try:
            shard_summary(path)
            with h5py.File(path, "r") as h:
                headers[k] = (str(h.attrs["config_digest"]), json.loads(h.attrs["episode_indices"]))
        except (DatasetError, KeyError, ValueError) as err:
            headers[k] = str(err)
    return headers


def _finished_shards(
    root: Path,
    cfg: GenerationConfig,
    num_shards: int,
    record: ChecksumRecord,
    truncate: bool,
    log: Callable[[str], None],
) -> set[int]:
    """Shards already on disk that are complete, made with this config, hold this run's
    episodes and match the SHA-256 recorded when they were written. Refuses shards of
    another config and a run that would drop finished episodes (unless `truncate`)."""

    g = cfg.generate
    config = cfg.model_dump(mode="json")
    digest = config_digest(config)
    for stale in (root / "data").glob("*.h5.tmp"):
        stale.unlink()  # a write killed before its rename (the lock says it is not running)
    headers = _shard_headers(root)
    for k, head in headers.items():
        if isinstance(head, tuple) and not digest_matches(head[0], config):
            raise DatasetError(
                f"{root} holds shards made with another config ({shard_name(k)}: digest "
                f"{head[0]} ≠ {digest}): their data differ from this config's (a finished "
                f"dataset's config is in {root / 'meta' / 'config.json'}); use another --out, "
                "or delete that directory to start over"
            )
    first = g.first_episode
    starts = {head[1][0] for k, head in headers.items() if k == 0 and isinstance(head, tuple)}
    if starts and starts != {first}:
        raise DatasetError(
            f"{root} starts at episode {starts.pop()}, but generate.first_episode = {first}: "
            "resuming would replace its episodes; keep its first_episode, or use another --out"
        )
    held = [
        max(head[1], default=first + k * g.episodes_per_shard) + 1 - first
        if isinstance(head, tuple)
        else k * g.episodes_per_shard + 1
        for k, head in headers.items()
    ]
    existing = max(held, default=0)
    if existing > g.episodes:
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
    manifest_sha = _previous_manifest_sha(root, config)
    done = set()
    for k in range(num_shards):
        name = shard_name(k)
        head = headers.get(k)
        if head is None:
            record.drop(name)
            continue
        path = root / "data" / name
        expected = record.sha256(name) or manifest_sha.get(name)
        wanted = list(shard_episode_range(cfg, k))
        if isinstance(head, str):
            log(f"{name} is corrupt or unfinished ({head}): regenerating it")
        elif head[1] != wanted:
            log(f"{name} holds episodes {_span(head[1])}: regenerating it with {_span(wanted)}")
        elif expected is None:
            log(f"{name} has no recorded checksum to verify it against: regenerating it")
        elif not record.matches(path, expected):
            log(
                f"{name} does not match the SHA-256 recorded when it was written (corrupt or "
                "changed since): regenerating it"
            )
        else:
            done.add(k)
            continue
        record.drop(name)
    record.save(required=True)
    return done


def generate(
    cfg: GenerationConfig,
    progress: bool = True,
    truncate: bool = False,
    log: Callable[[str], None] = _stderr,
) -> dict[str, Any]:
    """Generate (or resume) the dataset at `cfg.generate.out`; returns the manifest.

    Holds the directory's lock throughout (a second writer is refused, naming the holder).
    `truncate`: allow a run with fewer episodes than the directory holds to drop the rest.
    `log`: where resume decisions (shards regenerated, truncation) are reported.
    Ctrl-C raises GenerationInterrupted once the worker processes are stopped."""
    root = Path(cfg.generate.out)
    with DatasetLock(root):
        return _generate_locked(cfg, root, progress, truncate, log)


def _generate_locked(
    cfg: GenerationConfig,
    root: Path,
    progress: bool,
    truncate: bool,
    log: Callable[[str], None],
) -> dict[str, Any]:
    from sims.backends.base import config_backend_class

    g = cfg.generate
    num_shards = -(-g.episodes // g.episodes_per_shard)
    try:
        (root / "data").mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise DatasetError(
            f"cannot create {root / 'data'} ({err.strerror}); choose a writable --out"
        ) from None
    record = ChecksumRecord(root)
    todo = sorted(
        set(range(num_shards)) - _finished_shards(root, cfg, num_shards, record, truncate, log)
    )
    cls = config_backend_class(cfg)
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
    runner = {"ray": _run_ray, "stream": _run_stream}.get(g.executor, _run_local)
    steps, written = 0, 0
    shards = runner(cfg, todo, root)
    try:
        for summary in shards:
            record.add(summary["file"], summary["sha256"], summary["stat"])
            record.save(required=True)
            written += 1
            steps += summary["steps"]
            bar.update(summary["episodes"])
            bar.set_postfix(steps=steps)
    except KeyboardInterrupt:
        bar.close()
        raise GenerationInterrupted(root, num_shards - len(todo) + written, num_shards) from None
    finally:
        shards.close()  # on any exit: the workers stop and SIGINT's handler is back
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
        "last_run": {
            "seconds": elapsed,
            "shards_written": len(todo),
            "steps_written": steps,
            **({"split_s": shards.split_s} if hasattr(shards, "split_s") else {}),
        },
    }
    info = assemble_manifest(root, base, num_shards, record)
    write_json(root / "meta" / "config.json", base["config"])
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
    queue = None
    if devices:
        queue = ctx.Manager().Queue()
        for d in devices:
            queue.put(d)
    pool = ProcessPoolExecutor(
        min(workers, len(todo)), mp_context=ctx, initializer=_init_worker, initargs=(queue,)
    )
    with _SigintAtSafePoints() as sigint:
        try:
            with _workers_born_ignoring_sigint():
                pending = {pool.submit(generate_shard, cfg, k, str(root)) for k in todo}
            yield from sigint.results(pending)
        except BaseException:
            _stop_pool(pool)
            raise
        pool.shutdown()


class _Stream:
    """The `stream` executor: one backend of `max_worlds` worlds on `sim.device` runs the
    todo shards' episodes batch after batch with the device camera (`DeviceCamera`), while
    a process pool samples the next batch's episodes and writes finished shards (the same
    `write_shard` as every executor), so the device does not wait on sampling or the disk.
    Iterating yields shard summaries as shards finish; `split_s` then holds where the time
    went: build (model building and kernel loading/compiling), simulation (solver substeps
    with the device label reduction), copy (device → host), labels (host batch assembly,
    checks, schema rows), camera (device ray cast, draw and copy), sampling and writing
    (waited for, beyond what overlapped with the device)."""

    def __init__(self, cfg: GenerationConfig, todo: list[int], root: Path):
        self.cfg, self.todo, self.root = cfg, todo, root
        self.split_s: dict[str, float] = {}
        self._gen = self._run()

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return self._gen

    def close(self) -> None:
        self._gen.close()

    def _run(self) -> Iterator[dict[str, Any]]:
        from sims.backends.base import make_backend
        from sims.camera_device import DeviceCamera
        from sims.scene import sample_episode
        from sims.tool import Tool

        cfg, root = self.cfg, self.root
        episodes = [i for k in self.todo for i in shard_episode_range(cfg, k)]
        if not episodes:
            return
        t0 = time.perf_counter()
        backend = make_backend(cfg)
        if not hasattr(backend, "surface_device"):
            raise ValueError(
                f"generate.executor = 'stream' needs a device backend (warp); "
                f"sim.backend = {cfg.sim.backend!r} is not one: use executor 'local'"
            )
        b = backend.max_worlds
        waves = [episodes[j : j + b] for j in range(0, len(episodes), b)]
        camera = DeviceCamera(
            cfg.camera,
            Tool.from_spec(sample_episode(cfg, episodes[0])).surface_triangles,
            cfg.sim.device,
        )
        split = dict.fromkeys(
            ("build", "simulation", "copy", "labels", "camera", "sampling", "writing"), 0.0
        )
        self.split_s = split
        split["build"] += time.perf_counter() - t0
        digest = config_digest(cfg.model_dump(mode="json"))
        waiting: dict[int, dict[int, EpisodeResult]] = {k: {} for k in self.todo}
        per_shard = {k: len(shard_episode_range(cfg, k)) for k in self.todo}
        first, size = cfg.generate.first_episode, cfg.generate.episodes_per_shard
        ctx = mp.get_context("spawn")  # the parent holds a device context: no fork
        workers = max(1, cfg.generate.workers)
        with (
            ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker) as pool,
            _SigintAtSafePoints() as sigint,
        ):
            chunk = max(1, b // (4 * workers))
            with _workers_born_ignoring_sigint():
                ahead = pool.map(_sample_specs, [(cfg, c) for c in _chunks(waves[0], chunk)])
            writes: set = set()
            try:
                for i, _wave in enumerate(waves):
                    t = time.perf_counter()
                    specs = [s for part in ahead for s in part]
                    split["sampling"] += time.perf_counter() - t
                    sigint.check()
                    if i + 1 < len(waves):
                        nxt = [(cfg, c) for c in _chunks(waves[i + 1], chunk)]
                        ahead = pool.map(_sample_specs, nxt)
                    t = time.perf_counter()
                    with sigint.interruptible():
                        results = run_batch(backend, specs, camera, cfg)
                    wall = time.perf_counter() - t
                    st = backend.timings()
                    split["build"] += st.get("build", 0.0)
                    split["simulation"] += st.get("solver", 0.0)  # settling included
                    split["copy"] += st.get("readback", 0.0)
                    cam = camera.take_seconds()
                    split["camera"] += cam
                    backend_s = st.get("build", 0.0) + st.get("solver", 0.0)
                    split["labels"] += wall - backend_s - st.get("readback", 0.0) - cam
                    for r in results:
                        k = (r.spec.index - first) // size
                        waiting[k][r.spec.index] = r
                        if len(waiting[k]) == per_shard[k]:
                            shard = waiting.pop(k)
                            done = [shard[j] for j in sorted(shard)]
                            path = str(root / "data" / shard_name(k))
                            writes.add(pool.submit(_write_shard_job, path, k, digest, done))
                    finished = {f for f in writes if f.done()}
                    writes -= finished
                    for f in finished:
                        yield f.result()
                        sigint.check()
                t = time.perf_counter()
                yield from sigint.results(writes)
                split["writing"] += time.perf_counter() - t
            except BaseException:
                _stop_pool(pool)
                raise
        backend.close()


def _chunks(items: list[int], n: int) -> list[list[int]]:
    return [items[j : j + n] for j in range(0, len(items), n)]


def _sample_specs(args: tuple[GenerationConfig, list[int]]) -> list[Any]:
    from sims.scene import sample_episode

    cfg, indices = args
    return [sample_episode(cfg, i) for i in indices]


def _write_shard_job(path: str, k: int, digest: str, results: list[EpisodeResult]) -> dict:
    return write_shard(Path(path), k, digest, results)


def _run_stream(cfg: GenerationConfig, todo: list[int], root: Path) -> _Stream:
    return _Stream(cfg, todo, root)


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Stop a pool now: cancel queued shards and terminate the workers (a shard being
    written is left as `*.h5.tmp`, which the next run removes)."""
    terminate = getattr(pool, "terminate_workers", None)  # Python ≥ 3.14
    if terminate is not None:
        terminate()
    else:
        procs = list((getattr(pool, "_processes", None) or {}).values())
        for proc in procs:
            proc.terminate()
        for proc in procs:
            proc.join(5)
        for proc in procs:
            if proc.is_alive():  # stuck where SIGTERM cannot reach it
                proc.kill()
                proc.join(5)
    pool.shutdown(wait=False, cancel_futures=True)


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
