"""The episodes a calibration runs: a set's config and kinds, and running a config's episodes
without the camera (no label the loss uses depends on it)."""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from crossval.calibration.loss import Steps
from sims.config import ConfigError, GenerationConfig
from sims.fittable import with_values


def run_episodes(cfg: GenerationConfig, indices: Sequence[int]) -> dict[int, Steps | None]:
    """Episodes `indices` of `cfg` on its backend, without the camera, batched as far as the
    backend allows: index → step arrays, or None when rejected."""
    from sims.backends.base import make_backend
    from sims.episode import run_batch
    from sims.scene import sample_episode

    backend = make_backend(cfg)
    out: dict[int, Steps | None] = {}
    try:
        specs = [sample_episode(cfg, i) for i in indices]
        size = backend.max_worlds
        for k in range(0, len(specs), size):
            for res in run_batch(backend, specs[k : k + size], None, cfg):
                out[res.spec.index] = res.steps if res.status == "ok" else None
    finally:
        backend.close()
    return out


class EpisodeRunner:
    """Runs a config's episodes (`run_episodes`): in this process (`workers` 1), or split
    over `workers` spawned processes kept for the whole run, each running its share as this
    process would (every episode is independent of the others: the labels are the same)."""

    def __init__(self, workers: int = 1):
        self.workers = workers
        self._pool: ProcessPoolExecutor | None = None

    def __call__(self, cfg: GenerationConfig, indices: Sequence[int]) -> dict[int, Steps | None]:
        """Index → step arrays (None: rejected), in the order of `indices`."""
        if self.workers == 1 or len(indices) <= 1:
            return run_episodes(cfg, indices)
        if self._pool is None:
            self._pool = ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"))
        shares = [list(indices[k :: self.workers]) for k in range(self.workers)]
        futures = [self._pool.submit(run_episodes, cfg, s) for s in shares if s]
        out: dict[int, Steps | None] = {}
        for f in futures:
            out.update(f.result())
        return {i: out[i] for i in indices}

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None

    def __enter__(self) -> EpisodeRunner:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def batched(cfg: GenerationConfig, episodes: int) -> GenerationConfig:
    """`cfg` advancing up to `episodes` Warp worlds in one batch (other backends unchanged:
    MuJoCo's threads give no speedup on few cores, docs/backends.md)."""
    if cfg.sim.backend == "warp":
        return with_values(cfg, {"sim.warp.worlds": max(1, episodes)})
    return cfg


def with_seed(cfg: GenerationConfig, seed: int) -> GenerationConfig:
    """`cfg` sampling its episodes with `seed`."""
    return cfg if cfg.seed == seed else with_values(cfg, {"seed": seed})


def kinds(cfg: GenerationConfig, indices: Sequence[int]) -> dict[int, str]:
    """Episode → "primitive/shape" (`sims.scene.episode_kind`: it depends on the index only)."""
    from sims.scene import episode_kind

    return {i: "/".join(episode_kind(cfg, i)) for i in indices}


def check_every_kind(cfg: GenerationConfig, indices: Sequence[int], field: str) -> None:
    """Refuse a set that misses a (primitive, shape) of the scene (ConfigError naming `field`
    and how many consecutive episodes cover them all)."""
    scene = cfg.scene
    every = {f"{p}/{s}" for p in scene.primitives for s in scene.shapes}
    missing = sorted(every - set(kinds(cfg, indices).values()))
    if missing:
        raise ConfigError(
            f"{field}: episodes {indices[0]}..{indices[-1]} miss {', '.join(missing)} of "
            f"scene.primitives × scene.shapes; {len(every)} consecutive episodes hold every "
            "kind (raise its `episodes`, or narrow scene.shapes / scene.primitives)"
        )
