"""`drc agree` (simulators compared on identical episodes) and `drc crossval` (the train ×
test transfer matrix across simulators)."""

from __future__ import annotations

import argparse

from drc.options import add_set_option, config_from_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("agree", help="run identical episodes on several backends and compare")
    p.add_argument("--config", help="TOML config file (scene, policy, camera, sim sections)")
    p.add_argument("--backends", default="drake,mujoco", help="comma-separated backend names")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--out", default="runs/agreement", help="report directory")
    add_set_option(p)
    p.set_defaults(run=_agree)

    p = sub.add_parser(
        "crossval",
        help="train on each backend (and their mix), test on each: "
        "transfer matrices, agreement, heat maps",
    )
    p.add_argument("--config", help="TOML config file ([crossval] plus the other sections)")
    p.add_argument("--backends", help="override crossval.backends (comma-separated)")
    p.add_argument("--episodes", type=int, help="override crossval.episodes (per backend)")
    p.add_argument("--out", help="override crossval.out")
    p.add_argument("--no-mix", action="store_true", help="no model trained on the mix")
    add_set_option(p)
    p.set_defaults(run=_crossval)


def _names(text: str) -> list[str]:
    """A comma-separated list of backend names."""
    return [b.strip() for b in text.split(",") if b.strip()]


def _agree(args: argparse.Namespace) -> int:
    from pathlib import Path

    from crossval.agreement import markdown, run_agreement

    cfg = config_from_args(args)
    report = run_agreement(cfg, _names(args.backends), args.episodes, Path(args.out), progress=True)
    print(markdown(report))
    print(f"wrote {args.out}/agreement.json and agreement.md")
    return 0


def _crossval(args: argparse.Namespace) -> int:
    from pathlib import Path

    from crossval.matrix import run_crossval

    extra: dict[str, object] = {}
    if args.backends:
        extra["crossval.backends"] = _names(args.backends)
    if args.no_mix:
        extra["crossval.mix"] = False
    cfg = config_from_args(args, {"episodes": "crossval.episodes", "out": "crossval.out"}, extra)
    report = run_crossval(cfg, progress=True)
    out = Path(cfg.crossval.out)
    print((out / "crossval.md").read_text())
    print(
        f"wrote {out}/crossval.json, crossval.md, {len(report['figures'])} heat maps"
        + (" (everything reused)" if report["reused"] else "")
    )
    return 0
