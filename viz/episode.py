"""The episodes `drc render` shows: one read from a stored dataset, or one simulated afresh
on a named backend through the one episode runner (`sims.episode.run_episode`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sims.config import GenerationConfig


class VizError(ValueError):
    """A render or export request that cannot be carried out; the message says why."""


@dataclass
class EpisodeView:
    """One episode to draw: its metadata and schema step arrays (world frame, SI), the
    panel `label` (backend or dataset name) and, optionally, a model's `prediction`
    (`viz.predict.predict_episode`: arrays over the same steps, NaN where none)."""

    metadata: dict[str, Any]
    steps: dict[str, np.ndarray]
    label: str
    prediction: dict[str, np.ndarray] | None = None

    @property
    def num_steps(self) -> int:
        return len(self.steps["time"])

    @property
    def title(self) -> str:
        m = self.metadata
        return f"{self.label} · {m.get('primitive', '?')} · {m.get('shape', '?')} · #{m['index']}"


def index_ranges(indices: Sequence[int]) -> str:
    """Sorted integers as compact ranges: [0, 1, 2, 5, 7, 8] → "0–2, 5, 7–8"."""
    out: list[str] = []
    xs = sorted(indices)
    i = 0
    while i < len(xs):
        j = i
        while j + 1 < len(xs) and xs[j + 1] == xs[j] + 1:
            j += 1
        out.append(str(xs[i]) if i == j else f"{xs[i]}–{xs[j]}")
        i = j + 1
    return ", ".join(out) if out else "none"


def load_episode(root: str | Path, index: int, verify: bool = True) -> EpisodeView:
    """Episode `index` (its number in the dataset, as in `drc inspect` and the metadata) of
    a stored dataset. VizError names the indices the dataset holds when `index` is not one
    of its ok episodes, and the reason when it was rejected."""
    from sims.store import Dataset

    ds = Dataset(root, verify=verify)
    meta = ds.metadata()
    ok = [int(m["index"]) for m in meta if m.get("status") == "ok"]
    found = next((m for m in meta if int(m["index"]) == index), None)
    where = f"{Path(root)} holds ok episodes {index_ranges(ok)} ({len(ok)} of {len(meta)})"
    if found is None:
        raise VizError(f"--episode {index} is out of range: {where}")
    if found.get("status") != "ok":
        raise VizError(
            f"--episode {index} was rejected when generated ({found.get('reason', '?')}), "
            f"so it has no steps: {where}"
        )
    for ep in ds.episodes():
        if int(ep.metadata["index"]) == index:
            return EpisodeView(ep.metadata, ep.steps, label=str(ds.info.get("backend", "data")))
    raise VizError(f"--episode {index} is listed in {root} but its steps were not found")


def simulate_episode(cfg: GenerationConfig, index: int) -> EpisodeView:
    """Episode `index` of config `cfg` (scene sampled from `cfg.seed`), simulated now on
    `cfg.sim.backend` with the shared camera. VizError when the episode is rejected."""
    from sims.backends.base import make_backend
    from sims.camera import Camera
    from sims.episode import run_episode
    from sims.scene import sample_episode

    spec = sample_episode(cfg, index)
    backend = make_backend(cfg)
    try:
        result = run_episode(backend, spec, Camera(cfg.camera), cfg)
    finally:
        backend.close()
    if result.status != "ok" or result.steps is None:
        raise VizError(
            f"episode {index} of seed {cfg.seed} was rejected on {cfg.sim.backend}: {result.reason}"
        )
    return EpisodeView(result.metadata, result.steps, label=cfg.sim.backend)
