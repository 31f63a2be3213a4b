"""A calibration's report: Markdown (`calibration.md`), the calibrated config's header, and
the figures (the search's loss curve, the press test before and after)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from crossval.calibration.config import SET_NAMES

SET_TITLES = {
    "fit": "fit set (scores the search's candidates)",
    "choose": "choose set (picks among the candidates)",
    "report": "report set (another seed; seen by neither)",
}


def _set_line(name: str, s: dict[str, Any]) -> str:
    idx = s["episodes"]
    return f"{SET_TITLES[name]}: seed {s['seed']}, episodes {idx[0]}..{idx[-1]} ({len(idx)})"


def _agreement_rows(agreement: dict[str, Any]) -> list[str]:
    lines = [
        "| set | config | position mm | rotation ° | tool force N | env force N | tool point mm "
        "| loss | rejected |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name in SET_NAMES:
        for config, s in agreement.get(name, {}).items():
            lines.append(
                f"| {name} | {config} | {s['position_mm']['mean']:.3f} | "
                f"{s['rotation_deg']['mean']:.3f} | {s['tool_force_n']['mean']:.3f} | "
                f"{s['env_force_n']['mean']:.3f} | {s['tool_point_mm']['mean']:.2f} | "
                f"{s['loss']:.3f} | {len(s['rejected'])} |"
            )
    return lines


def _candidate_rows(report: dict[str, Any]) -> list[str]:
    lines = ["| candidate | fit loss | choose loss | |", "|---|---|---|---|"]
    for c in report["candidates"]:
        choose = "–" if c.get("choose_loss") is None else f"{c['choose_loss']:.3f}"
        mark = "chosen" if c["label"] == report["chosen"] else ""
        lines.append(f"| {c['label']} | {c['fit_loss']:.3f} | {choose} | {mark} |")
    return lines


def markdown(report: dict[str, Any]) -> str:
    """The report as Markdown: the sets, fitted values, the searches and the candidates, the
    agreement on every set (start, result, compared settings), the press test."""
    back, ref = report["backend"], report["reference"]
    lines = [f"# {back} calibrated to {ref}", ""]
    lines += [f"- {_set_line(n, s)}" for n, s in report["sets"].items()]
    lines += ["", "| parameter | option | start | fitted | bounds | meaning |"]
    lines.append("|---|---|---|---|---|---|")
    for n, p in report["params"].items():
        lines.append(
            f"| {n} | `{p['option']}` | {p['default']:.4g} | {p['fitted']:.4g} | "
            f"[{p['bounds'][0]:.4g}, {p['bounds'][1]:.4g}] {p['scale']} | {p['meaning']} |"
        )
    lines += ["", "Searches (loss on the fit set):", ""]
    for s in report["search"]["starts"]:
        lines.append(
            f"- start {s['start']}: {s['evaluations']} evaluations, loss {s['loss_start']:.3f} "
            f"at its start → {s['loss_best']:.3f}"
        )
    lines += ["", *_candidate_rows(report), ""]
    lines.append(
        "Agreement with the reference: mean per-step difference over the episodes both kept "
        "(`crossval.agreement.summarize`)."
    )
    lines += ["", *_agreement_rows(report["agreement"])]
    if "press" in report:
        p = report["press"]
        depths = [f"{1e3 * d:g} mm" for d in p["depths_m"]]
        lines += ["", "Press test (sims/press.py), force N past first touch", ""]
        lines += ["| | " + " | ".join(depths) + " |", "|---|" + "---|" * len(depths)]
        for key in (ref, "start", "fitted"):
            lines.append(f"| {key} | " + " | ".join(f"{f:.3f}" for f in p[key]) + " |")
    return "\n".join(lines) + "\n"


def header(report: dict[str, Any]) -> list[str]:
    """The calibrated config's comment lines: what it is, where its report is, the values."""
    back, ref = report["backend"], report["reference"]
    lines = [
        f"{back} calibrated to {ref} by `drc calibrate` (crossval/calibration/); the fitted "
        f"values are options of [sim.{back}] only.",
        f"Report: docs/results/calibration/README.md. Command: {report['command']}",
        "",
    ]
    for n, p in report["params"].items():
        lines.append(f"{p['option']} = {p['fitted']:.6g} (start {p['default']:.6g}): {n}")
    return lines


def loss_curve(logs: list[list[dict[str, Any]]], out: Path, title: str) -> None:
    """PNG of each evaluation's loss on the fit set and the best so far, per start."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=120)
    for k, log in enumerate(logs):
        y = np.array([e["loss"] for e in log])
        x = np.arange(len(y))
        ax.plot(x, y, ".", ms=3, color=f"C{k}", alpha=0.35)
        ax.plot(x, np.minimum.accumulate(y), "-", color=f"C{k}", label=f"start {k}, best so far")
    ax.axhline(logs[0][0]["loss"], color="0.3", ls="--", lw=1, label="the config's values")
    ax.set_yscale("log")
    ax.set_xlabel("evaluation")
    ax.set_ylabel("loss (fit set)")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def press_curve(report: dict[str, Any], out: Path) -> None:
    """PNG of the press test's force against depth: reference, backend before and after."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p, ref, back = report["press"], report["reference"], report["backend"]
    depth = 1e3 * np.asarray(p["depths_m"])
    fig, ax = plt.subplots(figsize=(5, 3.6), dpi=120)
    for key, label, style in (
        (ref, f"{ref} (reference)", "k-o"),
        ("start", f"{back}, start", "C3--s"),
        ("fitted", f"{back}, calibrated", "C0-^"),
    ):
        ax.plot(depth, p[key], style, label=label, ms=5)
    ax.set_xlabel("press depth past first touch, mm")
    ax.set_ylabel("tool force, N")
    ax.set_title(f"press test: {back} before / after calibration")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
