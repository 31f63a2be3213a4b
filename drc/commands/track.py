"""`drc track`: the paper's greedy pivot force-tracking controller, closed loop."""

from __future__ import annotations

import argparse

from drc.options import add_override, add_set_option, config_from_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("track", help="greedy pivot force tracking (paper Sec. VI-C) vs fixed d")
    p.add_argument("--config", help="TOML config file ([track] section; scene, camera, sim)")
    add_override(
        p,
        "--checkpoint",
        "track.checkpoint",
        help="model checkpoint (default: <train.out>/best.pt)",
    )
    add_override(
        p, "--backend", "sim.backend", help="simulator standing in for the robot (sim.backend)"
    )
    add_override(p, "--trials", "track.trials", type=int)
    add_override(p, "--out", "track.out", help="report directory (override track.out)")
    add_set_option(p)
    p.set_defaults(run=_track)


def _num(v: float | None, fmt: str = ".3f") -> str:
    return "–" if v is None else format(v, fmt)


def _track(args: argparse.Namespace) -> int:
    from tracking.controller import run_tracking

    cfg = config_from_args(args)
    summary = run_tracking(cfg)["summary"]
    for method in ("controller", "baseline"):
        s = summary[method]
        print(
            f"{method:>10}: mean |F − ν| {_num(s['mean_abs_error'])} N (first third "
            f"{_num(s['first_third'])}, last third {_num(s['last_third'])}; slope "
            f"{_num(s['slope_n_per_step'], '+.4f')} N/step)"
            + (
                f"; d at its limit {100 * s['at_d_limit']:.0f} % of steps"
                if s.get("at_d_limit") is not None
                else ""
            )
        )
    return 0
