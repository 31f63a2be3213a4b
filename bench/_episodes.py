"""What the device benchmarks (bench/warp_gpu.py, bench/mujoco_gpu.py) count and check on the
episodes of the one runner (`sims.episode.run_batch`)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np


def episode_counts(results) -> dict[str, int]:
    """Kept episodes, their steps, transitions and in-contact transitions (both ends of the
    transition with the tool in contact)."""
    steps = transitions = in_contact = ok = 0
    for r in results:
        if r.status != "ok":
            continue
        ok += 1
        touch = r.steps["tool_in_contact"]
        steps += len(touch)
        transitions += len(touch) - 1
        in_contact += int(np.sum(touch[:-1] & touch[1:]))
    return {
        "episodes_ok": ok,
        "steps": steps,
        "transitions": transitions,
        "in_contact_transitions": in_contact,
    }


def check_batch(cfg) -> dict[str, Any]:
    """`batched_vs_alone` for the first 3 episodes of `cfg` (3 worlds) with the host camera."""
    from sims.backends.base import make_backend
    from sims.camera import Camera
    from sims.scene import sample_episode

    backend = make_backend(cfg)
    try:
        specs = [sample_episode(cfg, i) for i in range(3)]
        return batched_vs_alone(backend, specs, Camera(cfg.camera), cfg)
    finally:
        backend.close()


def backend_split(timings: dict[str, float]) -> dict[str, float]:
    """A device backend's `timings()` as the benchmarks' split (s): build, solver with the
    device labels, device → host copy, host StepBatch assembly."""
    return {
        "build": timings["build"],
        "solver_and_device_labels": timings["solver"],
        "readback": timings["readback"],
        "host_step_results": timings["labels"],
    }


def batched_vs_alone(backend, specs, camera, cfg, blowup_step: int = 1) -> dict[str, Any]:
    """The same episodes batched and each alone on one backend: the largest difference of
    every float field (0 where a batched episode is bitwise its lone run); then the second
    episode thrown off (its gripper pushed 0.3 m in one step at `blowup_step`) in a batch
    with the others: its status and reason, and the others' statuses."""
    from sims.episode import run_batch

    batch = run_batch(backend, specs, camera, cfg)
    diffs: dict[str, Any] = {}
    for spec, together in zip(specs, batch, strict=True):
        alone = run_batch(backend, [spec], camera, cfg)[0]
        if together.steps is None or alone.steps is None:
            diffs["status_mismatch"] = together.status != alone.status
            continue
        n = min(len(together.steps["time"]), len(alone.steps["time"]))
        for k, x in together.steps.items():
            if x.dtype.kind == "f":
                d = float(np.abs(x[:n].astype(float) - alone.steps[k][:n].astype(float)).max())
                diffs[k] = max(diffs.get(k, 0.0), d)
    thrown = specs[1].actions.copy()
    thrown[blowup_step] = (0.3, 0.0, 0.0)
    bad = dataclasses.replace(specs[1], actions=thrown)
    res = run_batch(backend, [specs[0], bad, *specs[2:]], camera, cfg)
    return {
        "max_abs_diff_batched_vs_alone": diffs,
        "diverging_world": {
            "status": res[1].status,
            "reason": res[1].reason,
            "others_ok": [r.status for k, r in enumerate(res) if k != 1],
        },
    }
