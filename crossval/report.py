"""The cross-validation report: Markdown tables of every train × test matrix with transfer
ratios, the simulators' label disagreement beside the transfer gap, and one heat map per
metric (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

AGREEMENT_COLUMNS = (
    ("position_mm", "Δ position mm"),
    ("rotation_deg", "Δ rotation °"),
    ("tool_force_n", "Δ tool force N"),
    ("env_force_n", "Δ env force N"),
)
"""(agreement measure = matrix key, header): label disagreement next to the transfer ratio."""


def _num(v: float | None, digits: int = 3) -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v:.{digits}g}"


def _ratio(v: float | None) -> str:
    return "" if v is None else f" (×{v:.2f})"


def matrix_table(m: dict[str, Any]) -> list[str]:
    """One metric's matrix as Markdown rows: bold diagonal, transfer ratio off it, baseline."""
    cols = m["cols"]
    lines = [f"| trained on ↓ / tested on → | {' | '.join(cols)} |", "|---|" + "---|" * len(cols)]
    for i, row in enumerate(m["rows"]):
        cells = []
        for j, col in enumerate(cols):
            v = _num(m["values"][i][j])
            cells.append(f"**{v}**" if row == col else v + _ratio(m["ratio"][i][j]))
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    if m.get("baseline"):
        b = m["baseline"]
        lines.append(
            f"| {b['name']} (baseline) | " + " | ".join(_num(v) for v in b["values"]) + " |"
        )
    return lines


def agreement_table(ag: dict[str, Any], mats: dict[str, Any]) -> list[str]:
    """The physics gap beside the transfer gap: per pair of backends, the label disagreement
    of each AGREEMENT_COLUMNS measure and the transfer ratios A→B / B→A of that metric."""
    lines = [
        "",
        "## Physics gap vs transfer gap",
        "",
        f"Label disagreement of the simulators on the first {len(ag['indices'])} test "
        "episodes (per-step mean over the common steps; `agreement/agreement.md` has the "
        "breakdown) beside the transfer ratios A→B / B→A of the same quantity. A large "
        "ratio where the labels agree points at the model; one where they disagree, at "
        "the physics.",
        "",
        "| A / B | episodes | "
        + " | ".join(f"{h} | ratio A→B / B→A" for _, h in AGREEMENT_COLUMNS)
        + " |",
        "|---|---|" + "---|---|" * len(AGREEMENT_COLUMNS),
    ]
    for p in ag["pairs"].values():
        a, b = p["a"], p["b"]
        cells = []
        for key, _ in AGREEMENT_COLUMNS:
            m = mats[key]
            ra = m["ratio"][m["rows"].index(a)][m["cols"].index(b)]
            rb = m["ratio"][m["rows"].index(b)][m["cols"].index(a)]
            cells += [_num(p["all"][key]["mean"]), f"{_num(ra, 3)} / {_num(rb, 3)}"]
        lines.append(f"| {a} / {b} | {p['episodes_compared']} | " + " | ".join(cells) + " |")
    return lines


def columns_table(columns: dict[str, Any]) -> list[str]:
    """Which simulator and options each column runs (options at their defaults left out)."""
    if not columns:
        return []
    lines = [
        "| column | simulator | device | options other than the defaults |",
        "|---|---|---|---|",
    ]
    for name, c in columns.items():
        opts = ", ".join(f"{k} = {_value(v)}" for k, v in c["options"].items()) or "defaults"
        lines.append(f"| {name} | {c['backend']} | {c['device']} | {opts} |")
    return [*lines, ""]


def _value(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return str(v)


def markdown(report: dict[str, Any]) -> str:
    """The whole report (crossval.md)."""
    mats = report["matrices"]
    first = next(iter(report["evaluations"].values()), None) or {}
    sp = report["split"]
    lines = [
        f"# Cross-simulator transfer: {', '.join(report['models'])} models on "
        f"{', '.join(report['backends'])} test sets",
        "",
        f"{report['episodes_per_backend']} episodes per backend from identical specifications "
        f"(generation seed {report['seeds']['generation']}; train seed "
        f"{report['seeds']['train']}, split seed {report['seeds']['split']}). Test: "
        f"{len(sp['test'])} episodes ({'kept by every backend, ' if sp['common_test'] else ''}"
        f"{100 * sp['test_fraction']:.0f} % split by episode index), absent from every "
        f"training set{', the mix’s included' if 'mix' in report['models'] else ''}. "
        f"Horizon {first.get('horizon', '–')}."
        + (
            f" The mix model trains on {', '.join(report['mix_of'])}."
            if report.get("mix_of")
            else ""
        ),
        "",
        *columns_table(report.get("columns", {})),
        "Cell: error at horizon steps 1..H (mean over windows and steps) of the model trained "
        "on the row's data, on the column's test set; **bold**: in-domain; (×r): transfer "
        "ratio = cell / the column's in-domain cell.",
        "",
        "| model | train+val episodes | steps | "
        + " | ".join(f"windows on {b}" for b in report["backends"])
        + " |",
        "|---|---|---|" + "---|" * len(report["backends"]),
    ]
    for n in report["models"]:
        t = report["training_sets"][n]
        wins = [
            (report["evaluations"].get(f"{n}-on-{b}") or {}).get("windows", "–")
            for b in report["backends"]
        ]
        lines.append(f"| {n} | {t['ok']} | {t['steps']} | " + " | ".join(map(str, wins)) + " |")
    for m in mats.values():
        lines += ["", f"## {m['label']} ({m['unit']})", "", *matrix_table(m)]
        notes = []
        if m["geomean_transfer_ratio"] is not None:
            notes.append(
                f"geometric mean of off-diagonal transfer ratios {m['geomean_transfer_ratio']:.2f}"
            )
        if m["geomean_mix_ratio"] is not None:
            notes.append(f"mix / in-domain {m['geomean_mix_ratio']:.2f}")
        if notes:
            lines += ["", "; ".join(notes).capitalize() + "."]
    if report.get("agreement"):
        lines += agreement_table(report["agreement"], mats)
    lines += ["", "## Stages", "", "| stage | name | status | s |", "|---|---|---|---|"]
    for r in report["stages"]:
        lines.append(f"| {r['stage']} | {r['name']} | {r['status']} | {r['seconds']:.1f} |")
    lines += [
        "",
        "Files: crossval.json (everything here, per-step values included), "
        "heatmap-<metric>.png, config.json (resolved config), run.json (versions, seeds, "
        "split, stages), agreement/, eval/<model>-on-<backend>/, models/<model>/, "
        "data/.",
        "",
    ]
    return "\n".join(lines)


HEATMAP_DPI = 110


def _pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend (files only, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def heatmap_figure(m: dict[str, Any]) -> Any:
    """One matrix (`build_matrices` entry) as a matplotlib Figure: rows trained on (+ the
    baseline), columns tested on; cells coloured by error (masked where there is none),
    labelled with the value and the transfer ratio, the in-domain cells outlined."""
    plt = _pyplot()
    rows = list(m["rows"])
    vals = [[np.nan if v is None else v for v in r] for r in m["values"]]
    ratios = [list(r) for r in m["ratio"]]
    if m.get("baseline"):
        rows.append(f"{m['baseline']['name']}\n(baseline)")
        vals.append([np.nan if v is None else v for v in m["baseline"]["values"]])
        ratios.append([None] * len(m["cols"]))
    arr = np.array(vals, float)
    fig, ax = plt.subplots(figsize=(1.9 * len(m["cols"]) + 2.2, 0.8 * len(rows) + 1.6))
    im = ax.imshow(np.ma.masked_invalid(arr), cmap="viridis", aspect="auto")
    ax.set_xticks(range(len(m["cols"])), m["cols"])
    ax.set_yticks(range(len(rows)), rows)
    ax.set_xlabel("tested on")
    ax.set_ylabel("trained on")
    ax.set_title(f"{m['label']} ({m['unit']}), horizon mean")
    finite = arr[np.isfinite(arr)]
    mid = (finite.min() + finite.max()) / 2 if finite.size else 0.0
    for i in range(len(rows)):
        for j, col in enumerate(m["cols"]):
            v = arr[i, j]
            text = "–" if not np.isfinite(v) else f"{v:.3g}"
            if rows[i] == col:
                text += "\n(in-domain)"
            elif ratios[i][j] is not None:
                text += f"\n×{ratios[i][j]:.2f}"
            color = "black" if np.isfinite(v) and v > mid else "white"
            ax.text(j, i, text, ha="center", va="center", color=color, fontsize=9)
            if rows[i] == col:
                ax.add_patch(
                    plt.Rectangle(
                        (j - 0.5, i - 0.5), 1, 1, fill=False, edgecolor="red", linewidth=2
                    )
                )
    fig.colorbar(im, ax=ax, label=m["unit"])
    fig.tight_layout()
    return fig


def plot_heatmaps(report: dict[str, Any], out_dir: str | Path) -> list[Path]:
    """heatmap-<metric>.png per matrix of the report (`heatmap_figure`)."""
    plt = _pyplot()
    paths = []
    for key, m in report["matrices"].items():
        fig = heatmap_figure(m)
        paths.append(Path(out_dir) / f"heatmap-{key}.png")
        fig.savefig(paths[-1], dpi=HEATMAP_DPI)
        plt.close(fig)
    return paths
