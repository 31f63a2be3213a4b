"""Summary of docs/results/env-cqp/run.sh: every model's horizon-mean errors on Drake's test
set and on its own test split, each against the paper-losses model of its training set, the
goals met or not, and training costs. Writes summary.json and summary.md into --out.

    python docs/results/env-cqp/summarize.py runs/env-cqp --out docs/results/env-cqp
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))

from sims.jsonio import write_json, write_text  # noqa: E402

METRICS = (
    ("position_mm", "model", "position mm", 3),
    ("rotation_deg", "model", "rotation °", 3),
    ("tool_point_mm", "model", "tool point mm", 2),
    ("tool_force_n", "model", "tool force N", 3),
    ("env_force_n", "cqp", "env CQP N", 4),
    ("env_force_n", "mlp", "env MLP N", 3),
    ("env_force_n", "cqp_true_inputs", "env CQP true inputs N", 4),
    ("env_force_total_n", "cqp", "env total CQP N", 4),
    ("env_force_total_n", "mlp", "env total MLP N", 3),
    ("env_force_total_n", "cqp_true_inputs", "env total CQP true inputs N", 4),
    ("contact_accuracy", "model", "contact accuracy", 4),
)
"""eval.json horizon-mean metrics: (metric, method, column, digits)."""
ENV_GOAL_N = {"drake": 0.08, "mujoco_calibrated": 0.09, "paper_scale": 0.08}
"""Env force (CQP) on Drake's test set each training set's model should reach (paper_scale:
the paper's own target, for the paper-scale model fine-tuned by run.sh)."""
WORSE_ALLOWED = 1.05
"""Position, rotation, tool point and tool force may be at most this × the paper losses'."""
GUARDED = ("position_mm", "rotation_deg", "tool_point_mm", "tool_force_n")
BASELINE = "paper"
"""The variant trained with the paper's losses alone."""
TESTS = {
    "drake": "Drake's test set (600 episodes)",
    "drake416": "Drake's test set, its first 416 episodes (36000–36415)",
    "same": "own test split",
}
"""Test sets by the suffix of each model's eval-<test>/ directory (run.sh writes drake and
same; drake416: the test set's first 26 shards, evaluated while its generation ran)."""


def _read(path: Path) -> Any:
    return json.loads(path.read_text()) if path.is_file() else None


def _row(ev: dict[str, Any]) -> dict[str, float | None]:
    hm = ev["horizon_mean"]
    row = {f"{m}/{who}": hm[m][who]["mean"] for m, who, _, _ in METRICS}
    row["cqp_infeasible_fraction"] = ev["cqp_infeasible_fraction"]
    row["windows"] = ev["windows"]
    return row


def _costs(run: Path) -> dict[str, dict[str, float]]:
    """Training wall and CPU seconds by model (the sum over run.sh's invocations)."""
    out: dict[str, dict[str, float]] = {}
    path = run / "times.jsonl"
    for line in path.read_text().splitlines() if path.is_file() else []:
        t = json.loads(line)
        if t["stage"].startswith("train "):
            c = out.setdefault(t["stage"].removeprefix("train "), {"wall_s": 0.0, "cpu_s": 0.0})
            c["wall_s"] += t["wall_s"]
            c["cpu_s"] += t["cpu_s"]
    return out


def _goals(
    name: str, rows: dict[str, Any], base: dict[str, Any] | None, test: str
) -> dict[str, Any]:
    """The issue's goals on one test set: env force (CQP) under ENV_GOAL_N (on Drake's test
    set only) and the GUARDED metrics within WORSE_ALLOWED of the paper-losses model."""
    env = rows.get("env_force_n/cqp")
    goal = ENV_GOAL_N.get(name) if test.startswith("drake") else None
    out: dict[str, Any] = {"env_force_cqp_goal_n": goal}
    out["env_force_cqp_met"] = None if goal is None or env is None else env <= goal
    if base is not None:
        ratios = {m: rows[f"{m}/model"] / base[f"{m}/model"] for m in GUARDED}
        out["ratios_to_paper_losses"] = ratios
        out["others_within_5_percent"] = all(r <= WORSE_ALLOWED for r in ratios.values())
    return out


def summarize(run: str | Path) -> dict[str, Any]:
    run = Path(run)
    costs = _costs(run)
    sets: dict[str, Any] = {}
    for model_dir in sorted((run / "models").glob("*/*")):
        if not (model_dir / "best.pt").is_file():  # a run stopped before its first epoch
            continue
        name, variant = model_dir.parent.name, model_dir.name
        cfg = _read(model_dir / "config.json") or {}
        hist = _read(model_dir / "history.json") or []
        entry = {
            "train": {
                k: cfg.get("train", {}).get(k)
                for k in ("env_cqp_weight", "env_cqp_warmup_steps", "epochs", "dataset")
            },
            "steps": hist[-1]["step"] if hist else None,
            "cost": costs.get(f"{name}/{variant}"),
        }
        for test in TESTS:
            ev = _read(model_dir / f"eval-{test}" / "eval.json")
            if ev is not None:
                entry[test] = _row(ev)
        sets.setdefault(name, {})[variant] = entry
    for name, variants in sets.items():
        for test in TESTS:
            base = variants.get(BASELINE, {}).get(test)
            for entry in variants.values():
                if test in entry:
                    entry[f"goals_on_{test}"] = _goals(name, entry[test], base, test)
    return {
        "run": str(run),
        "sets": sets,
        "goals": {"env_force_cqp_n": ENV_GOAL_N, "others_at_most": WORSE_ALLOWED},
    }


def _cell(v: float | None, d: int, base: float | None) -> str:
    if v is None:
        return "–"
    ratio = f" (×{v / base:.2f})" if base else ""
    return f"{v:.{d}f}{ratio}"


def markdown(s: dict[str, Any]) -> str:
    lines = []
    for test, title in TESTS.items():
        if not any(test in e for v in s["sets"].values() for e in v.values()):
            continue
        lines += [f"### {title}", ""]
        head = "| trained on | variant | " + " | ".join(c for _, _, c, _ in METRICS)
        lines += [head + " | CQP infeasible | train CPU s |", "|" + "---|" * (len(METRICS) + 4)]
        for name, variants in s["sets"].items():
            base = variants.get(BASELINE, {}).get(test)
            for variant in sorted(variants, key=lambda v: (v != BASELINE, v)):
                e = variants[variant]
                if test not in e:
                    continue
                r = e[test]
                cells = [
                    _cell(
                        r[f"{m}/{w}"],
                        d,
                        None if variant == BASELINE or base is None else base[f"{m}/{w}"],
                    )
                    for m, w, _, d in METRICS
                ]
                cost = e.get("cost") or {}
                cpu = f"{cost['cpu_s']:.0f}" if cost else "–"
                inf = f"{100 * r['cqp_infeasible_fraction']:.1f} %"
                lines.append(f"| {name} | {variant} | " + " | ".join(cells) + f" | {inf} | {cpu} |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", help="run.sh's RUN directory")
    p.add_argument("--out", help="where summary.json and summary.md go (default: RUN)")
    args = p.parse_args(argv)
    s = summarize(args.run)
    out = Path(args.out or args.run)
    write_json(out / "summary.json", s)
    write_text(out / "summary.md", markdown(s))
    print(markdown(s))
    return 0


if __name__ == "__main__":
    sys.exit(main())
