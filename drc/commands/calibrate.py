"""`drc calibrate`: fit a fast simulator's own options to the reference simulator."""

from __future__ import annotations

import argparse
import shlex
import sys

from drc.options import add_set_option, check_dir_writable, comma_list, config_from_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate",
        help="fit a backend's options (sim.mujoco.*, sim.warp.*) so its episodes match the "
        "reference's labels; writes configs/calibrated/<backend>.toml and a report",
    )
    p.add_argument("--config", help="TOML config file (scene, tool, policy, sim sections)")
    p.add_argument("--backend", required=True, help="the backend to fit: mujoco | warp")
    p.add_argument("--reference", default="drake", help="the reference backend")
    p.add_argument("--episodes", type=int, default=10, help="calibration episodes")
    p.add_argument(
        "--first-episode",
        type=int,
        default=1000,
        help="index of the first calibration episode (disjoint from the validation ones)",
    )
    p.add_argument(
        "--validation", type=int, default=20, help="validation episodes 0..N-1 (0: none)"
    )
    p.add_argument(
        "--params",
        help="comma-separated parameters to fit (default: the backend's set; see "
        "crossval/calibrate.py PARAMETERS)",
    )
    p.add_argument("--max-evaluations", type=int, default=200, help="loss evaluations at most")
    p.add_argument("--max-minutes", type=float, help="stop the search after this long")
    p.add_argument("--seed", type=int, help="CMA-ES seed (default: the config's seed)")
    p.add_argument("--no-press", action="store_true", help="skip the press test before/after")
    p.add_argument("--out", help="report and search state (default runs/calibration/<backend>)")
    p.add_argument(
        "--config-out", help="calibrated config (default configs/calibrated/<backend>.toml)"
    )
    p.add_argument(
        "--cache",
        default="runs/calibration/reference",
        help="reference labels cache (keyed by config digest and episode)",
    )
    add_set_option(p)
    p.set_defaults(run=_calibrate)


def _calibrate(args: argparse.Namespace) -> int:
    from pathlib import Path

    from crossval.calibrate import run_calibration

    if args.max_evaluations < 1:
        raise ValueError(f"--max-evaluations must be >= 1, got {args.max_evaluations}")
    cfg = config_from_args(args)
    out = Path(args.out or f"runs/calibration/{args.backend}")
    config_out = Path(args.config_out or f"configs/calibrated/{args.backend}.toml")
    for path, flag in (
        (out, "--out"),
        (config_out.parent, "--config-out"),
        (args.cache, "--cache"),
    ):
        check_dir_writable(path, flag)
    report = run_calibration(
        cfg,
        args.backend,
        args.reference,
        args.episodes,
        out,
        config_out,
        Path(args.cache),
        first_episode=args.first_episode,
        validation=args.validation,
        param_names=comma_list(args.params) if args.params else None,
        max_evaluations=args.max_evaluations,
        max_seconds=None if args.max_minutes is None else 60 * args.max_minutes,
        seed=args.seed,
        press=not args.no_press,
        command="drc " + shlex.join(sys.argv[1:]) if sys.argv[1:] else "drc calibrate",
        progress=True,
    )
    print((out / "calibration.md").read_text())
    print(f"wrote {config_out} and {out}/calibration.json, calibration.md, loss.png")
    return 0 if report else 1
