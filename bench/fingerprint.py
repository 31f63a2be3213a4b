"""Fingerprints of small generated datasets: SHA-256 of every step field and of the episode
metadata (versions left out), per backend. Two runs of the same drc on the same machine give
the same fingerprints; comparing before and after a refactor shows it changed no data.

    python bench/fingerprint.py --out bench/results/fingerprint.json
    python bench/fingerprint.py --compare bench/results/fingerprint.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

OVERRIDES = {
    "tool.cells": 2,
    "policy.max_steps": 6,
    "policy.settle_time": 0.1,
    "camera.points": 32,
    "camera.width": 48,
    "camera.height": 36,
    "generate.episodes": 6,
    "generate.episodes_per_shard": 3,
    "generate.workers": 1,
    "sim.warp.worlds": 4,
}
"""Tiny episodes (every shape, push and pivot) that still touch every code path."""
VARIANTS: dict[str, dict[str, object]] = {
    "mujoco": {"sim.backend": "mujoco"},
    "drake": {"sim.backend": "drake"},
    "warp": {"sim.backend": "warp"},
    "mujoco-warp": {"sim.backend": "mujoco", "sim.mujoco.engine": "warp", "sim.mujoco.worlds": 4},
    "warp-stream": {"sim.backend": "warp", "generate.executor": "stream"},
    "mujoco-warp-stream": {
        "sim.backend": "mujoco",
        "sim.mujoco.engine": "warp",
        "sim.mujoco.worlds": 4,
        "generate.executor": "stream",
    },
}
"""Name → overrides: each backend (MuJoCo C and Drake on the CPU; Newton and MuJoCo Warp on
Warp's CPU device, `sim.device = "cpu"`), and the two device backends through the `stream`
executor (batches with the device camera) as well as the local one."""
VOLATILE_METADATA = ("backend_versions",)


def fingerprint(variant: str) -> dict[str, str]:
    from sims.config import load_generation_config
    from sims.generate import generate
    from sims.schema import STEP_FIELD_NAMES
    from sims.store import Dataset

    with tempfile.TemporaryDirectory() as tmp:
        cfg = load_generation_config(
            None, {**OVERRIDES, **VARIANTS[variant], "generate.out": f"{tmp}/data"}
        )
        generate(cfg, progress=False)
        ds = Dataset(f"{tmp}/data")
        digests = {name: hashlib.sha256() for name in (*STEP_FIELD_NAMES, "metadata")}
        for ep in ds.episodes():
            for name in STEP_FIELD_NAMES:
                digests[name].update(np.ascontiguousarray(ep.steps[name]).tobytes())
            meta = {k: v for k, v in ep.metadata.items() if k not in VOLATILE_METADATA}
            digests["metadata"].update(json.dumps(meta, sort_keys=True).encode())
        out = {k: v.hexdigest()[:16] for k, v in digests.items()}
        out["counts"] = json.dumps(ds.info["counts"], sort_keys=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "--backends", default=",".join(VARIANTS), help=f"variants: {', '.join(VARIANTS)}"
    )
    ap.add_argument("--out", default=None, help="write the fingerprints here (JSON)")
    ap.add_argument("--compare", default=None, help="compare with fingerprints in this file")
    args = ap.parse_args()
    names = args.backends.split(",")
    unknown = [b for b in names if b not in VARIANTS]
    if unknown:
        ap.error(f"--backends: unknown {', '.join(unknown)}; known: {', '.join(VARIANTS)}")
    result = {b: fingerprint(b) for b in names}
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=1))
        print(f"wrote {args.out}")
    if args.compare:
        ref = json.loads(Path(args.compare).read_text())
        differ = {b: [k for k in fp if ref.get(b, {}).get(k) != fp[k]] for b, fp in result.items()}
        for b, keys in differ.items():
            print(f"{b}: {'identical' if not keys else 'differs in ' + ', '.join(keys)}")
        sys.exit(1 if any(differ.values()) else 0)
    if not args.out:
        print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
