"""`drc agree`: simulators compared on identical episodes."""

from __future__ import annotations

import argparse

from drc.options import add_set_option, comma_list, config_from_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("agree", help="run identical episodes on several backends and compare")
    p.add_argument("--config", help="TOML config file (scene, policy, camera, sim sections)")
    p.add_argument("--backends", default="drake,mujoco", help="comma-separated backend names")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--out", default="runs/agreement", help="report directory")
    add_set_option(p)
    p.set_defaults(run=_agree)


def _agree(args: argparse.Namespace) -> int:
    from pathlib import Path

    from crossval.agreement import markdown, run_agreement

    cfg = config_from_args(args)
    report = run_agreement(
        cfg, comma_list(args.backends), args.episodes, Path(args.out), progress=True
    )
    print(markdown(report))
    print(f"wrote {args.out}/agreement.json and agreement.md")
    return 0
