"""`drc calibrate`: fit a fast simulator's own options to the reference simulator, configured
by the `[calibrate]` section (crossval.calibration.config) like every other command."""

from __future__ import annotations

import argparse
import shlex

from drc.options import add_override, add_set_option, check_dir_writable, config_from_args
from sims.config import ConfigError

REMOVED_FLAGS: dict[str, tuple[str, bool]] = {
    "--reference": ("calibrate.reference='drake'", True),
    "--episodes": ("calibrate.fit.episodes=30", True),
    "--first-episode": ("calibrate.fit.first_episode=1000", True),
    "--validation": (
        "calibrate.choose.episodes=24 (picks the result) and calibrate.report.episodes=30 "
        "with calibrate.report.seed=1 (reports it; 0 episodes: none)",
        True,
    ),
    "--params": ('\'calibrate.params=["youngs_scale", "damping"]\'', True),
    "--max-evaluations": ("calibrate.max_evaluations=200", True),
    "--max-minutes": ("calibrate.max_minutes=30", True),
    "--seed": ("calibrate.cma_seed=0", True),
    "--no-press": ("calibrate.press=false", False),
    "--cache": ("calibrate.cache='runs/calibration/reference'", True),
}
"""Flags `drc calibrate` took before it read `[calibrate]`: flag → (the `--set` that does
the same now, whether the flag took a value). Given, they are refused with that hint."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate",
        help="fit a backend's options (sim.mujoco.*, sim.warp.*) so its episodes match the "
        "reference's labels on a fit set, choose on a second set, report on a third of another "
        "seed; writes configs/calibrated/<backend>.toml and a report",
    )
    p.add_argument(
        "--config", help="TOML config file ([calibrate] plus the scene, tool, policy, sim sections)"
    )
    add_override(p, "--backend", "calibrate.backend", help="the backend to fit: mujoco | warp")
    add_override(p, "--out", "calibrate.out", help="report and search state (calibrate.out)")
    add_override(
        p, "--config-out", "calibrate.config_out", help="calibrated config (calibrate.config_out)"
    )
    for flag, (_, takes_value) in REMOVED_FLAGS.items():
        dest = "removed_" + flag[2:].replace("-", "_")
        if takes_value:
            p.add_argument(flag, dest=dest, help=argparse.SUPPRESS)
        else:
            p.add_argument(flag, dest=dest, action="store_true", help=argparse.SUPPRESS)
    add_set_option(p)
    p.set_defaults(run=_calibrate)


def _refuse_removed(args: argparse.Namespace) -> None:
    given = [f for f in REMOVED_FLAGS if getattr(args, "removed_" + f[2:].replace("-", "_"))]
    if given:
        hints = "; ".join(f"{f} → --set {REMOVED_FLAGS[f][0]}" for f in given)
        raise ConfigError(
            f"{', '.join(given)}: drc calibrate reads its settings from the [calibrate] section "
            f"of --config now (crossval/calibration/config.py); instead: {hints}"
        )


def _calibrate(args: argparse.Namespace) -> int:
    from pathlib import Path

    from crossval.calibration.run import run_calibration

    _refuse_removed(args)
    cfg = config_from_args(args)
    calib = cfg.calibrate
    for path, field in (
        (calib.out_dir(), "calibrate.out"),
        (calib.config_path().parent, "calibrate.config_out"),
        (Path(calib.cache), "calibrate.cache"),
    ):
        check_dir_writable(path, field)
    command = "drc " + shlex.join(args.argv)
    report = run_calibration(cfg, calib, command=command, progress=True)
    out = calib.out_dir()
    if calib.search_only:
        print(
            f"{report['search']['evaluations']} evaluations in {out}/start-*/; run again "
            "without calibrate.search_only to choose, report and write the config"
        )
        return 0
    print((out / "calibration.md").read_text())
    print(f"wrote {calib.config_path()} and {out}/calibration.json, calibration.md, loss.png")
    return 0
