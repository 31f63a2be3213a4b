"""Summary of a paper-scale run (docs/results/paper-scale/run.sh): dataset and window counts
next to the paper's (Sec. V), the evaluation on the same simulator's test split and on the
Drake test set side by side with the paper's stated results, force tracking, and the wall
time of every stage. Writes `<run>/summary.json` and `<run>/summary.md`.

    python -m drc.paper_summary runs/paper-scale
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from learning.train import SELECT_KEY
from sims.jsonio import write_json

PAPER_COUNTS = {
    "train_episodes": 30_000,
    "val_episodes": 3_000,
    "test_episodes": 3_000,
    "train_transitions": 262_780,
    "val_transitions": 66_199,
}
"""Sec. V: 5,000 push + 5,000 pivot trajectories per shape class for training, 500 + 500 per
class for validation and for test; the in-contact transitions it reports."""

METRICS = {
    "position_mm": ("position mm", "model"),
    "rotation_deg": ("rotation °", "model"),
    "tool_point_mm": ("tool point mm", "model"),
    "tool_force_n": ("tool force N", "model"),
}
"""eval.json horizon-mean metrics of the table: key → (column, estimator)."""
TARGETS = {
    "position_mm": ("position", "mm", "position_mm"),
    "rotation_deg": ("rotation", "°", "rotation_deg"),
    "tool_point_mm": ("tool point", "mm", "tool_point_mm"),
    "tool_force_n": ("tool force", "N", "tool_force_n"),
    "env_force_cqp_n": ("env force (CQP)", "N", "env_force_n"),
}
"""The paper's targets (Sec. V): row key → (name, unit, key in eval.json's paper_targets)."""
MODEL_FIELDS = (
    "cloud_points",
    "point_widths",
    "vertex_widths",
    "hidden",
    "head_hidden",
    "latent_size",
    "horizon",
    "epochs",
    "windows_per_epoch",
    "batch_size",
    "group_windows",
    "lr",
    "precision",
)
"""The `[train]` fields that say which model trained, and how (from train/config.json)."""


def _read(path: Path) -> Any:
    return json.loads(path.read_text()) if path.is_file() else None


def _eval_row(ev: dict[str, Any]) -> dict[str, float]:
    hm = ev["horizon_mean"]
    row = {k: hm[k][who]["mean"] for k, (_, who) in METRICS.items()}
    row["position_rigid_mm"] = hm["position_mm"]["rigid"]["mean"]
    row["rotation_rigid_deg"] = hm["rotation_deg"]["rigid"]["mean"]
    row["env_force_cqp_n"] = hm["env_force_n"]["cqp"]["mean"]
    row["env_force_mlp_n"] = hm["env_force_n"]["mlp"]["mean"]
    return row


def _summed(times: list[dict[str, Any]]) -> dict[str, float]:
    """Wall seconds by stage, summed over run.sh's invocations (a resumed stage's parts)."""
    out: dict[str, float] = {}
    for t in times:
        out[t["stage"]] = out.get(t["stage"], 0.0) + t["seconds"]
    return out


def _hosts(times: list[dict[str, Any]]) -> dict[str, list[str]]:
    """The machines each stage ran on (a run split between a GPU and a CPU machine)."""
    out: dict[str, list[str]] = {}
    for t in times:
        hosts = out.setdefault(t["stage"], [])
        if t.get("host") and t["host"] not in hosts:
            hosts.append(t["host"])
    return out


def _targets(row: dict[str, float] | None, targets: dict[str, float] | None) -> list[dict]:
    """One entry per paper target: the value on the evaluated set and whether it is met."""
    if not row or not targets:
        return []
    return [
        {"target": name, "unit": unit, "bound": targets[tkey], "value": row[key]}
        | {"met": bool(row[key] < targets[tkey])}
        for key, (name, unit, tkey) in TARGETS.items()
    ]


def summarize(run: str | Path) -> dict[str, Any]:
    """Collect a run directory's results into one dict (absent stages are None)."""
    run = Path(run)
    fast = _read(run / "data" / "fast" / "meta" / "info.json")
    drake = _read(run / "data" / "drake-test" / "meta" / "info.json")
    train = _read(run / "train" / "run.json")
    train_cfg = (_read(run / "train" / "config.json") or {}).get("train", {})
    history = _read(run / "train" / "history.json") or []
    evals = {k: _read(run / "eval" / k / "eval.json") for k in ("same", "drake")}
    track = _read(run / "track" / "track.json")
    times = []
    if (run / "times.jsonl").is_file():
        times = [json.loads(line) for line in (run / "times.jsonl").read_text().splitlines()]
    counts: dict[str, Any] = {"paper": PAPER_COUNTS}
    if fast:
        counts["fast_data"] = {"backend": fast["backend"], **fast["counts"]}
    if train:
        split = train["dataset"]["split_episodes"]
        counts["split_episodes"] = {k: len(v) for k, v in split.items()}
        counts["windows"] = train["dataset"]["windows"]
    if evals["same"]:
        counts["windows"] = {**counts.get("windows", {}), "test": evals["same"]["windows"]}
    if drake:
        counts["drake_test"] = drake["counts"]
    best = min(history, key=lambda h: h[SELECT_KEY]) if history else None
    rows = {k: (_eval_row(v) if v else None) for k, v in evals.items()}
    paper_targets = next((v["paper_targets"] for v in evals.values() if v), None)
    return {
        "run": str(run),
        "counts": counts,
        "training": None
        if not train
        else {
            "parameters": train["parameters"],
            "model": {k: train_cfg[k] for k in MODEL_FIELDS if k in train_cfg},
            "device": train["device"],
            "versions": train["versions"],
            "epochs_done": history[-1]["epoch"] if history else 0,
            "best": best,
        },
        "evaluation": rows,
        "paper_targets": paper_targets,
        "targets_on_drake": _targets(rows["drake"], paper_targets),
        "tracking": None if not track else {**track["summary"], "trials": len(track["trials"])},
        "stage_seconds": _summed(times),
        "stage_hosts": _hosts(times),
    }


def _count_row(name: str, ours: int | None, paper_key: str) -> str:
    """One row of the counts table: this run's count beside the paper's (PAPER_COUNTS)."""
    unit = " transitions" if paper_key.endswith("transitions") else ""
    mine = "–" if ours is None else f"{ours:,}"
    return f"| {name} | {mine} | {PAPER_COUNTS[paper_key]:,}{unit} |"


def _markdown(s: dict[str, Any]) -> str:
    c, lines = s["counts"], [f"# Paper-scale run `{s['run']}`", ""]
    split, windows = c.get("split_episodes", {}), c.get("windows", {})
    lines += [
        "| count | this run | paper |",
        "|---|---|---|",
        _count_row("training episodes", split.get("train"), "train_episodes"),
        _count_row("validation episodes", split.get("val"), "val_episodes"),
        _count_row("test episodes", split.get("test"), "test_episodes"),
        _count_row("training windows (in contact)", windows.get("train"), "train_transitions"),
        _count_row("validation windows", windows.get("val"), "val_transitions"),
        "",
    ]
    cols = [name for name, _ in METRICS.values()] + ["env force CQP N", "env force MLP N"]
    lines += ["| tested on | " + " | ".join(cols) + " | Rigid position / rotation |"]
    lines += ["|---" * (len(cols) + 2) + "|"]
    keys = [*METRICS, "env_force_cqp_n", "env_force_mlp_n"]
    for name, row in s["evaluation"].items():
        if row:
            vals = " | ".join(f"{row[k]:.3f}" for k in keys)
            rigid = f"{row['position_rigid_mm']:.3f} / {row['rotation_rigid_deg']:.3f}"
            lines.append(f"| {name} | {vals} | {rigid} |")
    t = s["paper_targets"]
    if t:
        targets = [t[k] for k in METRICS] + [t["env_force_n"]]
        lines.append("| paper | " + " | ".join(f"< {v}" for v in targets) + " | CQP better | – |")
    if s["targets_on_drake"]:
        lines += [
            "",
            "The paper's targets on Drake's test set, by the model trained on the fast data:",
        ]
        lines += [
            f"- {t['target']} < {t['bound']:g} {t['unit']}: {t['value']:.3f} — "
            + ("met" if t["met"] else "**not met**")
            for t in s["targets_on_drake"]
        ]
    trained = s["training"]
    if trained:
        model = ", ".join(f"{k} {v}" for k, v in trained["model"].items())
        lines += [
            "",
            f"Model: {trained['parameters']:,} parameters ({model}); {trained['epochs_done']}"
            f" epochs done on {trained['device']}.",
        ]
    if s["tracking"]:
        tr = s["tracking"]
        lines += [
            "",
            f"Tracking on Drake ({tr['trials']} trials): controller "
            f"{tr['controller']['mean_abs_error']:.3f} N vs fixed-d baseline "
            f"{tr['baseline']['mean_abs_error']:.3f} N; controller at its d limit "
            f"{100 * tr['controller']['at_d_limit']:.0f} % of steps.",
        ]
    if s["stage_seconds"]:
        hosts = s.get("stage_hosts", {})
        lines += ["", "| stage | seconds | machine |", "|---|---|---|"]
        lines += [
            f"| {k} | {v:.1f} | {', '.join(hosts.get(k, [])) or '–'} |"
            for k, v in s["stage_seconds"].items()
        ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", help="the run directory (RUN of run.sh)")
    args = p.parse_args(argv)
    run = Path(args.run)
    if not (run / "times.jsonl").is_file():
        print(
            f"drc.paper_summary: error: {run} holds no paper-scale run (no times.jsonl): give "
            "the RUN directory of docs/results/paper-scale/run.sh",
            file=sys.stderr,
        )
        return 2
    summary = summarize(run)
    write_json(run / "summary.json", summary)
    text = _markdown(summary)
    (run / "summary.md").write_text(text)
    sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
