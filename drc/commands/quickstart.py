"""`drc quickstart`: generate a dataset, train, run the CQP on the labels, evaluate — the main
job on a small default. Each stage resumes or reuses what an earlier run finished."""

from __future__ import annotations

import argparse
from pathlib import Path

from drc.options import add_set_option, config_from_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("quickstart", help="generate → train → CQP → evaluate, printed and saved")
    p.add_argument("--config", default="configs/quickstart.toml")
    add_set_option(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from contactqp.dataset import dataset_floor, format_floor
    from learning.evaluate import evaluate, format_table, resolve_evaluate
    from learning.train import train
    from sims.generate import generate
    from sims.inspect import format_inspection, inspect_dataset
    from sims.jsonio import write_json, write_text

    cfg = config_from_args(args)
    data = cfg.generate.out
    print(f"[1/4] generate {cfg.generate.episodes} {cfg.sim.backend} episodes → {data}")
    generate(cfg)
    print(format_inspection(inspect_dataset(data, verify=False)))
    print(f"[2/4] train → {cfg.train.out}")
    best = train(cfg, resume=_last_checkpoint(cfg.train.out))
    print("[3/4] CQP on the dataset's true tool forces and contacts")
    floor = dataset_floor(data)
    print(format_floor(floor))
    ec = resolve_evaluate(
        cfg.evaluate.model_copy(
            update={"checkpoint": str(best), "dataset": cfg.evaluate.dataset or data}
        ),
        cfg.train.out,
    )
    print(f"[4/4] evaluate {best} on the held-out test episodes → {ec.out}")
    result = evaluate(best, ec)
    table = format_table(result) + scale_note(cfg.generate.episodes)
    print(table)
    summary = Path(cfg.train.out).parent / "summary.md"
    write_text(
        summary,
        f"# Quickstart\n\n## Evaluation (test episodes)\n\n{table}\n\n"
        f"## CQP on true labels\n\n{format_floor(floor)}\n",
    )
    write_json(summary.with_suffix(".json"), {"evaluation": result, "cqp": floor})
    print(f"saved {summary} and {summary.with_suffix('.json')}")
    return 0


SCALE_NOTE_BELOW = 2000
"""Episodes below which the quickstart's table says it is not expected to meet the paper's
targets (docs/results/drake-test-600 trained on 1,800 episodes)."""


def scale_note(episodes: int) -> str:
    """What the `paper` row of a run of `episodes` episodes can be compared with."""
    if episodes >= SCALE_NOTE_BELOW:
        return ""
    return (
        f"\n\nThe `paper` row is the paper's results at its scale (30,000 training episodes, 50 "
        f"epochs); a {episodes}-episode run is expected to miss some of them (tool force, env "
        "force by CQP). At 1,800 training episodes and 5 epochs (docs/results/drake-test-600) "
        "the model meets the position, rotation, tool point and tool force targets and misses "
        "env force by CQP (0.104 N against < 0.08 N); the paper-scale chain is "
        "docs/results/paper-scale."
    )


def _last_checkpoint(out: str) -> str | None:
    last = Path(out) / "last.pt"
    return str(last) if last.is_file() else None
