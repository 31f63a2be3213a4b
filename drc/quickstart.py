"""`drc quickstart`: generate a dataset, train, run the CQP on the labels, evaluate — the main
job on a small default. Each stage resumes or reuses what an earlier run finished."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sims.cli import add_set_option


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("quickstart", help="generate → train → CQP → evaluate, printed and saved")
    p.add_argument("--config", default="configs/quickstart.toml")
    add_set_option(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from contactqp.dataset import dataset_floor, format_floor
    from drc.config import load_config
    from learning.evaluate import evaluate, format_table
    from learning.train import train
    from sims.cli import overrides_from_args
    from sims.generate import generate
    from sims.inspect import format_inspection, inspect_dataset

    cfg = load_config(args.config, overrides_from_args(args, {}))
    data = cfg.generate.out
    print(f"[1/4] generate {cfg.generate.episodes} {cfg.sim.backend} episodes → {data}")
    generate(cfg)
    print(format_inspection(inspect_dataset(data, verify=False)))
    print(f"[2/4] train → {cfg.train.out}")
    best = train(cfg, resume=_last_checkpoint(cfg.train.out))
    print("[3/4] CQP on the dataset's true tool forces and contacts")
    floor = dataset_floor(data)
    print(format_floor(floor))
    out = Path(cfg.evaluate.out or Path(cfg.train.out).parent / "eval")
    print(f"[4/4] evaluate {best} on the held-out test episodes → {out}")
    result = evaluate(
        best,
        data,
        out,
        split=cfg.evaluate.split,
        rho=cfg.evaluate.rho,
        device="cpu",
        contact_height=cfg.evaluate.contact_height,
    )
    table = format_table(result)
    print(table)
    summary = Path(cfg.train.out).parent / "summary.md"
    summary.write_text(
        f"# Quickstart\n\n## Evaluation (test episodes)\n\n{table}\n\n"
        f"## CQP on true labels\n\n{format_floor(floor)}\n"
    )
    (summary.with_suffix(".json")).write_text(
        json.dumps({"evaluation": result, "cqp": floor}, indent=1, default=str)
    )
    print(f"saved {summary} and {summary.with_suffix('.json')}")
    return 0


def _last_checkpoint(out: str) -> str | None:
    last = Path(out) / "last.pt"
    return str(last) if last.is_file() else None
