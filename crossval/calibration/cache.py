"""Labels computed once per episode and kept on disk: the reference's, so every search,
choice and report on the same episodes shares them, and those of the settings a report
compares with (the same in every run that names them)."""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from crossval.calibration.episodes import EpisodeRunner
from crossval.calibration.loss import Steps
from sims.config import GenerationConfig
from sims.jsonio import write_json

FIRST_LABEL_SCHEMA = "1.0"
"""The step schema (`sims.schema.SCHEMA_VERSION`) of every cache written before the schema's
version entered the key: a cache of this schema keeps the config's digest as its name, the
digests the calibration reports show."""


def label_digest(cfg: GenerationConfig) -> str:
    """The key of `cfg`'s cached labels: 16 hex digits of what decides them — the config's
    `sims.store.generation_content` (the fields that change the data, the seed among them,
    PHYSICS_VERSION and the backend's BACKEND_PHYSICS revision) and the step schema's version
    where it is not FIRST_LABEL_SCHEMA. While the schema is that one the key is the config's
    `config_digest`. Simulator package versions are not in it, as they are not in a
    dataset's digest (docs/results/calibration/README.md)."""
    import sims.schema
    from sims.store import content_digest, generation_content

    content = generation_content(cfg.model_dump(mode="json"))
    if sims.schema.SCHEMA_VERSION != FIRST_LABEL_SCHEMA:
        content["schema_version"] = sims.schema.SCHEMA_VERSION
    return content_digest(content)


class LabelCache:
    """A config's labels of single episodes on disk: `root/<digest>/<index>.npz` (or
    `<index>.rejected.json`), `<digest>` the config's `label_digest`, so any change that
    changes the labels — an option, the seed, PHYSICS_VERSION, the backend's physics
    revision (`sims.store.BACKEND_PHYSICS`) or the step schema — changes the key. Labels
    stored under another key (e.g. before a revision bump) are not read: the first run
    after the change misses and simulates them again, into the new key's directory; the
    old directory stays until removed."""

    def __init__(self, root: str | Path, cfg: GenerationConfig):
        self.cfg = cfg
        self.digest = label_digest(cfg)
        self.dir = Path(root) / self.digest
        self.dir.mkdir(parents=True, exist_ok=True)
        meta = self.dir / "config.json"
        if not meta.exists():
            write_json(meta, cfg.model_dump(mode="json"))

    def _paths(self, i: int) -> tuple[Path, Path]:
        return self.dir / f"{i:08d}.npz", self.dir / f"{i:08d}.rejected.json"

    def get(
        self,
        indices: Sequence[int],
        progress: Callable[[str], None] | None = None,
        runner: EpisodeRunner | None = None,
    ) -> dict[int, Steps | None]:
        """Episode index → step arrays (None: the config rejected it); episodes not on
        disk are simulated (`runner`'s workers at a time, each stored as it comes) first."""
        runner = runner or EpisodeRunner()
        missing = [i for i in indices if not any(p.exists() for p in self._paths(i))]
        for k in range(0, len(missing), runner.workers):
            group = missing[k : k + runner.workers]
            t0 = time.perf_counter()
            for i, steps in runner(self.cfg, group).items():
                data, rejected = self._paths(i)
                if steps is None:
                    write_json(rejected, {"index": i})
                else:
                    tmp = data.with_suffix(".tmp.npz")
                    np.savez(tmp, **steps)
                    os.replace(tmp, data)
            if progress:
                progress(f"reference episodes {group}: {time.perf_counter() - t0:.1f} s")
        out: dict[int, Steps | None] = {}
        for i in indices:
            data, rejected = self._paths(i)
            if rejected.exists():
                out[i] = None
            else:
                with np.load(data) as z:
                    out[i] = {k: z[k] for k in z.files}
        return out
