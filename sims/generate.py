"""The generation driver: episodes → shards → manifest, with worker processes, resume and a
progress bar. Shard k always holds episodes [k·S, (k+1)·S) and episode i is fully decided by
(config, i), so the output is the same whatever the worker count or interruptions.

One writer at a time: `generate` holds the directory's lock (`sims.lock.DatasetLock`) from
before it looks at the directory until the manifest is written, and every file it or its
workers rename into the directory is checked against that lock first (`LockOwner`). Workers
die with the parent (`sims.signals.die_with_parent`), so a parent killed with `kill -9`
leaves no writer behind; SIGTERM stops the run like Ctrl-C. A resume checks a finished
shard's SHA-256 against the one recorded when it was written before it parses anything in
it, keeps it only if they match, regenerates any other, saying which, and refuses to drop
finished episodes unless asked to truncate."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import platform
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from sims.config import GenerationConfig
from sims.episode import EpisodeResult, run_batch
from sims.jsonio import write_json
from sims.lock import DatasetLock, LockOwner
from sims.resume import finished_shards, shard_episode_range
from sims.signals import Terminated, die_with_parent
from sims.store import (
    MANIFEST,
    ChecksumRecord,
    DatasetError,
    assemble_manifest,
    config_digest,
    shard_name,
    write_shard,
)

_WORKER: dict[str, Any] = {}


class GenerationInterrupted(KeyboardInterrupt):
    """Ctrl-C (SIGINT) or SIGTERM during `generate`: the workers are stopped, the finished
    shards are kept and a rerun resumes. `signum` says which signal."""

    def __init__(self, root: Path, finished: int, total: int, signum: int = signal.SIGINT):
        super().__init__(root, finished, total, signum)
        self.root, self.finished, self.total, self.signum = root, finished, total, signum

    def __str__(self) -> str:
        how = "terminated (SIGTERM)" if self.signum == signal.SIGTERM else "interrupted"
        return (
            f"{how}: {self.finished} of {self.total} shards of {self.root} are finished "
            "and kept, its workers stopped; run the same command again to resume"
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


_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_BROKEN_GRACE_S = 1.0  # s: how long a broken pool waits for the signal that may have broken it


class _SigintAtSafePoints:
    """Ctrl-C or SIGTERM while a process pool runs, raised as KeyboardInterrupt (Terminated
    for SIGTERM) only where no lock of `concurrent.futures` is held. A KeyboardInterrupt
    inside `wait()` or `Future.result()` can leave a future's lock taken by the main thread;
    the pool's manager thread then blocks on it for ever and the interpreter hangs at exit,
    joining that thread. So a signal only sets a flag, which `check()` raises at safe
    points, except inside `interruptible()` (simulation in this process), where it is
    raised at once. Outside the main thread it does nothing (a signal only reaches the main
    thread)."""

    def __init__(self) -> None:
        self.pending: int | None = None
        self.immediate = False
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> _SigintAtSafePoints:
        if threading.current_thread() is threading.main_thread():
            for signum in _STOP_SIGNALS:
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc: Any) -> None:
        for signum, previous in self._previous.items():
            signal.signal(signum, previous)
        self._previous = {}

    def _handle(self, signum: int, frame: Any) -> None:
        self.pending = signum
        if self.immediate:
            self.check()

    def check(self) -> None:
        if self.pending is not None:
            raise Terminated if self.pending == signal.SIGTERM else KeyboardInterrupt

    def results(self, futures: set) -> Iterator[Any]:
        """The futures' results as they finish, looking for a Ctrl-C every `_POLL_S`. A pool
        broken by a signal (SIGTERM to the whole process group kills the workers too)
        raises that signal's exception."""
        pending = set(futures)
        while pending:
            finished, pending = wait(pending, timeout=_POLL_S, return_when=FIRST_COMPLETED)
            self.check()
            for fut in finished:
                yield self.result(fut)
                self.check()

    def result(self, fut: Any) -> Any:
        """`fut.result()`; a worker that died is this run's signal if one came, else an
        error that says what happened."""
        try:
            return fut.result()
        except BrokenProcessPool:
            end = time.monotonic() + _BROKEN_GRACE_S
            while self.pending is None and time.monotonic() < end:
                time.sleep(0.02)
            self.check()
            raise DatasetError(
                "a worker process of this run died (killed, or out of memory?); the finished "
                "shards are kept: run the same command again to resume (fewer --workers if "
                "memory is short)"
            ) from None

    @contextlib.contextmanager
    def interruptible(self) -> Iterator[None]:
        self.check()
        self.immediate = True
        try:
            yield
        finally:
            self.immediate = False


def _init_worker(parent_pid: int, devices: Any = None) -> None:
    """Pool initializer: die with the parent, leave Ctrl-C to it (it stops the pool), and
    take the next device from the queue, if any."""
    die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if devices is not None:
        _WORKER["device"] = devices.get()


def _worker_pool(workers: int, ctx: Any, devices: Any = None) -> ProcessPoolExecutor:
    """A pool of `workers` processes started by `ctx` that die with this one and leave Ctrl-C
    to it (`_init_worker`); `devices`: a queue of devices, one per worker."""
    return ProcessPoolExecutor(
        workers, mp_context=ctx, initializer=_init_worker, initargs=(os.getpid(), devices)
    )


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


def generate_shard(
    cfg: GenerationConfig, k: int, root: str, owner: LockOwner | None = None
) -> dict[str, Any]:
    """Simulate shard k's episodes in batches of the backend's world count and write it
    (renamed into place only while `owner`, the writer's lock, still holds `root`)."""
    from sims.scene import sample_episode

    backend, camera = _worker_backend(cfg)
    specs = [sample_episode(cfg, i) for i in shard_episode_range(cfg, k)]
    results: list[EpisodeResult] = []
    b = len(specs) if backend.refills else backend.max_worlds
    for j in range(0, len(specs), b):
        results.extend(run_batch(backend, specs[j : j + b], camera, cfg))
    digest = config_digest(cfg.model_dump(mode="json"))
    return write_shard(Path(root) / "data" / shard_name(k), k, digest, results, owner)


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr)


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
    Ctrl-C or SIGTERM raises GenerationInterrupted once the worker processes are stopped."""
    root = Path(cfg.generate.out)
    with DatasetLock(root) as lock:
        return _generate_locked(cfg, lock, progress, truncate, log)


def _generate_locked(
    cfg: GenerationConfig,
    lock: DatasetLock,
    progress: bool,
    truncate: bool,
    log: Callable[[str], None],
) -> dict[str, Any]:
    from sims.backends.base import config_backend_class

    g = cfg.generate
    root = lock.root
    num_shards = -(-g.episodes // g.episodes_per_shard)
    try:
        (root / "data").mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise DatasetError(
            f"cannot create {root / 'data'} ({err.strerror}); choose a writable --out"
        ) from None
    record = ChecksumRecord(root)
    todo = sorted(
        set(range(num_shards)) - finished_shards(root, cfg, num_shards, record, truncate, log)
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
    shards = runner(cfg, todo, root, lock.owner)
    try:
        for summary in shards:
            record.add(summary["file"], summary["sha256"], summary["stat"])
            lock.check()
            record.save(required=True)
            written += 1
            steps += summary["steps"]
            bar.update(summary["episodes"])
            bar.set_postfix(steps=steps)
    except KeyboardInterrupt as err:
        signum = signal.SIGTERM if isinstance(err, Terminated) else signal.SIGINT
        finished = num_shards - len(todo) + written
        raise GenerationInterrupted(root, finished, num_shards, signum) from None
    finally:
        bar.close()  # before any message about the stop, which then stands on its own line
        shards.close()  # on any exit: the workers stop and SIGINT's handler is back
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
    info = assemble_manifest(root, base, num_shards, record, lock)
    lock.check()
    write_json(root / "meta" / "config.json", base["config"])
    return info


def _run_local(
    cfg: GenerationConfig, todo: list[int], root: Path, owner: LockOwner
) -> Iterator[dict[str, Any]]:
    """Shards in this process (one worker) or a process pool; yields shard summaries."""
    devices = cfg.generate.devices
    workers = len(devices) if devices else cfg.generate.workers
    if not devices and (workers == 1 or len(todo) <= 1):
        for k in todo:
            yield generate_shard(cfg, k, str(root), owner)
        return
    ctx = mp.get_context("spawn")
    queue = None
    if devices:
        queue = ctx.Manager().Queue()
        for d in devices:
            queue.put(d)
    pool = _worker_pool(min(workers, len(todo)), ctx, queue)
    with _SigintAtSafePoints() as sigint:
        try:
            with _workers_born_ignoring_sigint():
                pending = {pool.submit(generate_shard, cfg, k, str(root), owner) for k in todo}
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

    def __init__(self, cfg: GenerationConfig, todo: list[int], root: Path, owner: LockOwner):
        self.cfg, self.todo, self.root, self.owner = cfg, todo, root, owner
        self.split_s: dict[str, float] = {}
        self._gen = self._run()

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return self._gen

    def close(self) -> None:
        self._gen.close()

    def _run(self) -> Iterator[dict[str, Any]]:
        cfg, root = self.cfg, self.root
        episodes = [i for k in self.todo for i in shard_episode_range(cfg, k)]
        if not episodes:
            return
        t0 = time.perf_counter()
        backend, camera = self._open_device(episodes[0])
        b = backend.max_worlds
        waves = [episodes[j : j + b] for j in range(0, len(episodes), b)]
        split = dict.fromkeys(
            ("build", "simulation", "copy", "labels", "camera", "sampling", "writing"), 0.0
        )
        self.split_s = split
        split["build"] += time.perf_counter() - t0
        digest = config_digest(cfg.model_dump(mode="json"))
        self._waiting: dict[int, dict[int, EpisodeResult]] = {k: {} for k in self.todo}
        ctx = mp.get_context("spawn")  # the parent holds a device context: no fork
        workers = max(1, cfg.generate.workers)
        with (
            _worker_pool(workers, ctx) as pool,
            _SigintAtSafePoints() as sigint,
        ):
            chunk = max(1, b // (4 * workers))
            with _workers_born_ignoring_sigint():
                ahead = pool.map(_sample_specs, [(cfg, c) for c in _chunks(waves[0], chunk)])
            writes: set = set()
            try:
                for i in range(len(waves)):
                    t = time.perf_counter()
                    specs = [s for part in ahead for s in part]
                    split["sampling"] += time.perf_counter() - t
                    sigint.check()
                    if i + 1 < len(waves):
                        nxt = [(cfg, c) for c in _chunks(waves[i + 1], chunk)]
                        ahead = pool.map(_sample_specs, nxt)
                    results = self._simulate(backend, camera, specs, sigint)
                    for k, done in self._complete_shards(results):
                        path = str(root / "data" / shard_name(k))
                        job = (path, k, digest, done, self.owner)
                        writes.add(pool.submit(_write_shard_job, *job))
                    finished = {f for f in writes if f.done()}
                    writes -= finished
                    for f in finished:
                        yield sigint.result(f)
                        sigint.check()
                t = time.perf_counter()
                yield from sigint.results(writes)
                split["writing"] += time.perf_counter() - t
            except BaseException:
                _stop_pool(pool)
                raise
        backend.close()

    def _open_device(self, first_episode: int) -> tuple[Any, Any]:
        """The device backend of this config and the device camera of its tool."""
        from sims.backends.base import make_backend
        from sims.camera_device import DeviceCamera
        from sims.scene import sample_episode
        from sims.tool import Tool

        cfg = self.cfg
        backend = make_backend(cfg)
        if not backend.on_device:
            raise ValueError(
                f"generate.executor = 'stream' needs a device backend (warp); "
                f"sim.backend = {cfg.sim.backend!r} is not one: use executor 'local'"
            )
        camera = DeviceCamera(
            cfg.camera,
            Tool.from_spec(sample_episode(cfg, first_episode)).surface_triangles,
            cfg.sim.device,
        )
        return backend, camera

    def _simulate(
        self, backend: Any, camera: Any, specs: list[Any], sigint: _SigintAtSafePoints
    ) -> list[EpisodeResult]:
        """One batch of episodes through the runner; its time added to `split_s`."""
        split = self.split_s
        t = time.perf_counter()
        with sigint.interruptible():
            results = run_batch(backend, specs, camera, self.cfg)
        wall = time.perf_counter() - t
        st = backend.timings()
        split["build"] += st.get("build", 0.0)
        split["simulation"] += st.get("solver", 0.0)  # settling included
        split["copy"] += st.get("readback", 0.0)
        cam = camera.take_seconds()
        split["camera"] += cam
        backend_s = st.get("build", 0.0) + st.get("solver", 0.0)
        split["labels"] += wall - backend_s - st.get("readback", 0.0) - cam
        return results

    def _complete_shards(self, results: list[EpisodeResult]) -> list[tuple[int, list]]:
        """(k, its results in episode order) of each shard these results complete."""
        cfg = self.cfg
        first, size = cfg.generate.first_episode, cfg.generate.episodes_per_shard
        out = []
        for r in results:
            k = (r.spec.index - first) // size
            self._waiting[k][r.spec.index] = r
            if len(self._waiting[k]) == len(shard_episode_range(cfg, k)):
                shard = self._waiting.pop(k)
                out.append((k, [shard[j] for j in sorted(shard)]))
        return out


def _chunks(items: list[int], n: int) -> list[list[int]]:
    return [items[j : j + n] for j in range(0, len(items), n)]


def _sample_specs(args: tuple[GenerationConfig, list[int]]) -> list[Any]:
    from sims.scene import sample_episode

    cfg, indices = args
    return [sample_episode(cfg, i) for i in indices]


def _write_shard_job(
    path: str, k: int, digest: str, results: list[EpisodeResult], owner: LockOwner
) -> dict:
    return write_shard(Path(path), k, digest, results, owner)


def _run_stream(cfg: GenerationConfig, todo: list[int], root: Path, owner: LockOwner) -> _Stream:
    return _Stream(cfg, todo, root, owner)


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Stop a pool now: cancel queued shards and terminate the workers (a shard being
    written is left as a `*.tmp` file, which the next run, holding the lock, removes)."""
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


def _run_ray(
    cfg: GenerationConfig, todo: list[int], root: Path, owner: LockOwner
) -> Iterator[dict[str, Any]]:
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
        remote_owner = LockOwner(str(root.resolve()), owner.token)
        pending = [task.remote(cfg, k, str(root.resolve()), remote_owner) for k in todo]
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
