"""`drc cqp DATASET`: the relaxed CQP on a dataset's own labels — the simulator's true tool
point and force and its true ground contacts — against the simulator's env-force labels.

This is the floor under the learned pipeline's env-force error: what remains is the CQP's
modelling (quasi-static balance, minimum-norm squeeze forces, ρ) and the dynamics present in
the labels. Reported per primitive and per shape for the dataset's backend.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .common import RHO
from .labels import labels_floor


def dataset_floor(
    root: str | Path, rho: float = RHO, max_steps: int = 0, verify: bool = True
) -> dict[str, Any]:
    """Solve the relaxed CQP for every in-contact step of every ok episode of a dataset.

    Ground contacts are the vertices the simulator says carry force (`vertex_contact`); the
    error per step is the mean over those vertices of ‖f_cqp − f_label‖ (N). Returns the
    backend, overall and per-group summaries (see `labels_floor`). `max_steps` > 0 stops
    after that many steps (for quick looks). `verify`: the dataset checks of
    `sims.store.Dataset` (checksums, shard set, finite labels); False reads it as it is."""
    from sims.store import Dataset

    ds = Dataset(root, verify=verify)
    fields = (
        "block_pose",
        "vertex_contact",
        "tool_point",
        "tool_force",
        "env_force",
        "tool_in_contact",
    )
    rows: dict[str, list[np.ndarray]] = {k: [] for k in (*fields, "vertices", "mass", "mu")}
    groups: list[tuple[str, str]] = []
    for ep in ds.episodes(fields):
        m, s = ep.metadata, ep.steps
        keep = s["tool_in_contact"] & s["vertex_contact"].any(1)
        n = int(keep.sum())
        if not n:
            continue
        verts = np.zeros((5, 2))
        verts[: m["num_vertices"]] = m["vertices"]
        for k in fields:
            rows[k].append(s[k][keep])
        rows["vertices"].append(np.broadcast_to(verts, (n, 5, 2)))
        rows["mass"].append(np.full(n, m["mass"]))
        rows["mu"].append(np.full(n, m["mu_ground"]))
        groups += [(m["primitive"], m["shape"])] * n
        if max_steps and len(groups) >= max_steps:
            break
    if not groups:
        raise ValueError(f"{root} has no in-contact steps with ground contact")
    a = {k: np.concatenate(v) for k, v in rows.items()}
    gravity = float(ds.info["config"]["scene"]["gravity"])
    r = labels_floor(
        a["block_pose"],
        a["vertices"],
        a["vertex_contact"],
        a["tool_point"],
        a["tool_force"],
        a["env_force"],
        a["mass"],
        a["mu"],
        gravity=gravity,
        rho=rho,
    )
    n_c = a["vertex_contact"].sum(1)
    step_error = (r["vertex_error"] * a["vertex_contact"]).sum(1) / np.maximum(n_c, 1)
    labels = np.array([f"{p}/{s}" for p, s in groups])
    by_group = {}
    for key in [*sorted({p for p, _ in groups}), *sorted(set(labels))]:
        sel = labels == key if "/" in key else np.char.startswith(labels, key + "/")
        by_group[key] = {
            "steps": int(sel.sum()),
            "vertex_error_mean": float(step_error[sel].mean()),
            "vertex_error_median": float(np.median(step_error[sel])),
            "net_error_mean": float(r["net_error"][sel].mean()),
        }
    return {
        "dataset": str(root),
        "backend": ds.info["backend"],
        "rho": rho,
        "overall": r["summary"],
        "by_group": by_group,
    }


def format_floor(result: dict[str, Any]) -> str:
    """Markdown table of `dataset_floor`."""
    o = result["overall"]
    lines = [
        f"CQP on true labels — `{result['dataset']}` ({result['backend']}), ρ = {result['rho']:g}:"
        f" {o['steps']} in-contact steps, {100 * o['infeasible_fraction']:.2f} % infeasible",
        "",
        "| group | steps | env force error mean (N) | median (N) | net force error mean (N) |",
        "|---|---|---|---|---|",
        f"| all | {o['steps']} | {o['vertex_error_mean']:.4f} | {o['vertex_error_median']:.4f} |"
        f" {o['net_error_mean']:.4f} |",
    ]
    for key, g in result["by_group"].items():
        lines.append(
            f"| {key} | {g['steps']} | {g['vertex_error_mean']:.4f} |"
            f" {g['vertex_error_median']:.4f} | {g['net_error_mean']:.4f} |"
        )
    return "\n".join(lines)
