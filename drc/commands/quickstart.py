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
    table = format_table(result)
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


def _last_checkpoint(out: str) -> str | None:
    last = Path(out) / "last.pt"
    return str(last) if last.is_file() else None
