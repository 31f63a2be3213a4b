"""`drc agree` (simulators compared on identical episodes) and `drc crossval` (the train ×
test transfer matrix across simulators)."""

from __future__ import annotations

import argparse

from sims.cli import add_set_option


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("agree", help="run identical episodes on several backends and compare")
    p.add_argument("--config", help="TOML config file (scene, policy, camera, sim sections)")
    p.add_argument("--backends", default="drake,mujoco", help="comma-separated backend names")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--out", default="runs/agreement", help="report directory")
    add_set_option(p)
    p.set_defaults(run=_agree)

    p = sub.add_parser("track", help="greedy pivot force tracking (paper Sec. VI-C) vs fixed d")
    p.add_argument("--config", help="TOML config file ([track] section; scene, camera, sim)")
    p.add_argument("--checkpoint", help="model checkpoint (default: <train.out>/best.pt)")
    p.add_argument("--backend", help="simulator standing in for the robot (sim.backend)")
    p.add_argument("--trials", type=int, help="override track.trials")
    p.add_argument("--out", help="report directory (override track.out)")
    add_set_option(p)
    p.set_defaults(run=_track)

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


def _crossval(args: argparse.Namespace) -> int:
    from pathlib import Path

    from crossval.matrix import run_crossval
    from drc.config import load_config
    from sims.cli import overrides_from_args

    overrides = overrides_from_args(args, {"episodes": "crossval.episodes", "out": "crossval.out"})
    if args.backends:
        overrides["crossval.backends"] = [b.strip() for b in args.backends.split(",") if b.strip()]
    if args.no_mix:
        overrides["crossval.mix"] = False
    cfg = load_config(args.config, overrides)
    report = run_crossval(cfg, progress=True)
    out = Path(cfg.crossval.out)
    print((out / "crossval.md").read_text())
    print(
        f"wrote {out}/crossval.json, crossval.md, {len(report['figures'])} heat maps"
        + (" (everything reused)" if report["reused"] else "")
    )
    return 0


def _track(args: argparse.Namespace) -> int:
    from drc.config import load_config
    from sims.cli import overrides_from_args
    from tracking.controller import run_tracking

    cfg = load_config(
        args.config,
        overrides_from_args(
            args,
            {
                "checkpoint": "track.checkpoint",
                "backend": "sim.backend",
                "trials": "track.trials",
                "out": "track.out",
            },
        ),
    )
    summary = run_tracking(cfg)["summary"]

    def num(v: float | None, fmt: str = ".3f") -> str:
        return "–" if v is None else format(v, fmt)

    for method in ("controller", "baseline"):
        s = summary[method]
        print(
            f"{method:>10}: mean |F − ν| {num(s['mean_abs_error'])} N (first third "
            f"{num(s['first_third'])}, last third {num(s['last_third'])}; slope "
            f"{num(s['slope_n_per_step'], '+.4f')} N/step)"
        )
    return 0
