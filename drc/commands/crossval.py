"""`drc crossval`: the train × test transfer matrix across simulators."""

from __future__ import annotations

import argparse

from drc.options import add_override, add_set_option, comma_list, config_from_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "crossval",
        help="train on each backend (and their mix), test on each: "
        "transfer matrices, agreement, heat maps",
    )
    p.add_argument("--config", help="TOML config file ([crossval] plus the other sections)")
    p.add_argument("--backends", help="override crossval.backends (comma-separated)")
    add_override(p, "--episodes", "crossval.episodes", "per backend", type=int)
    add_override(p, "--out", "crossval.out")
    p.add_argument("--no-mix", action="store_true", help="no model trained on the mix")
    add_set_option(p)
    p.set_defaults(run=_crossval)


def _crossval(args: argparse.Namespace) -> int:
    from pathlib import Path

    from crossval.matrix import run_crossval

    extra: dict[str, object] = {}
    if args.backends:
        extra["crossval.backends"] = comma_list(args.backends)
    if args.no_mix:
        extra["crossval.mix"] = False
    cfg = config_from_args(args, extra)
    report = run_crossval(cfg, progress=True)
    out = Path(cfg.crossval.out)
    print((out / "crossval.md").read_text())
    print(
        f"wrote {out}/crossval.json, crossval.md, {len(report['figures'])} heat maps"
        + (" (everything reused)" if report["reused"] else "")
    )
    return 0
