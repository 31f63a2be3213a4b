"""`drc inspect`: what a dataset holds, from its manifest and its step arrays."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from sims.store import Dataset

RANGE_FIELDS = ("block_pose", "ee_pose", "tool_force", "tool_point", "env_force", "tool_wrench")


def inspect_dataset(root: str | Path, verify: bool = True) -> dict[str, Any]:
    """Summary dict: counts, per-kind counts, field ranges, balance residual statistics,
    block travel, rejected episodes with their reasons.

    verify: besides what every reader checks (`sims.store.Dataset`: writer lock, shard set,
    checksums), recount the shards against the manifest and read every field of every
    episode, refusing non-finite labels. Without it only the manifest and the fields the
    summary needs are read."""
    ds = Dataset(root, verify=verify)
    info = ds.info
    if verify:
        ds.check_counts()
    residual, in_contact, travel, rot = [], [], [], []
    fields = None if verify else ("balance_residual", "tool_in_contact", "block_pose")
    for ep in ds.episodes(fields):
        touch = ep.steps["tool_in_contact"]
        residual.append(ep.steps["balance_residual"][touch])
        in_contact.append(touch.mean())
        bp = ep.steps["block_pose"]
        travel.append(abs(bp[-1, 0] - bp[0, 0]))
        rot.append(abs(bp[-1, 2] - bp[0, 2]))
    res = np.concatenate(residual) if residual else np.zeros((0, 3))
    absres = np.abs(res)
    meta = ds.metadata()
    reasons = Counter(m["reason"] for m in meta if m["status"] != "ok")
    stats = info["stats"]
    return {
        "root": str(root),
        "backend": info["backend"],
        "backend_versions": info["backend_versions"],
        "counts": info["counts"],
        "in_contact_fraction": float(np.mean(in_contact)) if in_contact else 0.0,
        "ranges": {
            f: {"min": stats[f]["min"], "max": stats[f]["max"]}
            for f in RANGE_FIELDS
            if f in stats and stats[f].get("count")
        },
        "balance_residual": {
            "steps": len(res),
            "median_abs": np.median(absres, 0).tolist() if len(res) else None,
            "p95_abs": np.percentile(absres, 95, 0).tolist() if len(res) else None,
            "max_abs": absres.max(0).tolist() if len(res) else None,
        },
        "block_travel_m": {
            "median": float(np.median(travel)) if travel else 0.0,
            "max": float(np.max(travel)) if travel else 0.0,
        },
        "block_rotation_rad": {
            "median": float(np.median(rot)) if rot else 0.0,
            "max": float(np.max(rot)) if rot else 0.0,
        },
        "rejected": [
            {"index": m["index"], "reason": m["reason"]} for m in meta if m["status"] != "ok"
        ],
        "rejection_reasons": dict(reasons),
    }


def format_inspection(s: dict[str, Any]) -> str:
    """Human-readable report of `inspect_dataset`."""
    c = s["counts"]
    lines = [
        f"dataset {s['root']}  backend {s['backend']} {s['backend_versions']}",
        f"episodes {c['episodes']}  ok {c['ok']}  rejected {c['rejected']}  steps {c['steps']}"
        f"  (tool in contact on {100 * s['in_contact_fraction']:.0f}% of steps)",
        "ok episodes by primitive/shape: "
        + ", ".join(f"{k} {v}" for k, v in c["ok_by_primitive_shape"].items()),
        "field ranges (in-contact steps, world frame):",
    ]
    for f, r in s["ranges"].items():
        lo = np.array2string(np.asarray(r["min"]), precision=4, suppress_small=True)
        hi = np.array2string(np.asarray(r["max"]), precision=4, suppress_small=True)
        lines.append(f"  {f:<12} min {lo}  max {hi}")
    b = s["balance_residual"]
    if b["steps"]:
        fmt = lambda v: "(" + ", ".join(f"{x:.2e}" for x in v) + ")"  # noqa: E731
        lines.append(
            f"balance residual |fx, fz, τ| over {b['steps']} in-contact steps: median "
            f"{fmt(b['median_abs'])}  p95 {fmt(b['p95_abs'])}  max {fmt(b['max_abs'])} (N, N, N·m)"
        )
    lines.append(
        f"block travel median {1e3 * s['block_travel_m']['median']:.1f} mm (max "
        f"{1e3 * s['block_travel_m']['max']:.1f}); rotation median "
        f"{np.degrees(s['block_rotation_rad']['median']):.1f}° (max "
        f"{np.degrees(s['block_rotation_rad']['max']):.1f}°)"
    )
    if s["rejected"]:
        lines.append(f"rejected episodes ({len(s['rejected'])}):")
        lines += [f"  #{r['index']}: {r['reason']}" for r in s["rejected"][:20]]
        if len(s["rejected"]) > 20:
            lines.append(f"  … and {len(s['rejected']) - 20} more: {s['rejection_reasons']}")
    return "\n".join(lines)
