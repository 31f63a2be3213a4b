"""`drc agree` (and the cross-validation commands): simulators compared on identical episodes."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("agree", help="run identical episodes on several backends and compare")
    p.add_argument("--config", help="TOML config file (scene, policy, camera, sim sections)")
    p.add_argument("--backends", default="drake,mujoco", help="comma-separated backend names")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--out", default="runs/agreement", help="report directory")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override any config field, value in TOML syntax (repeatable)")
    p.set_defaults(run=_agree)


def _agree(args: argparse.Namespace) -> int:
    from pathlib import Path

    from crossval.agreement import markdown, run_agreement
    from drc.config import load_config
    from sims.cli import overrides_from_args

    cfg = load_config(args.config, overrides_from_args(args, {}))
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    report = run_agreement(cfg, backends, args.episodes, Path(args.out), progress=True)
    print(markdown(report))
    print(f"wrote {args.out}/agreement.json and agreement.md")
    return 0
