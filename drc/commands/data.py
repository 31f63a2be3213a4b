"""`drc generate` and `drc inspect`."""

from __future__ import annotations

import argparse
import json

from drc.options import add_override, add_set_option, add_verify_option, config_from_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("generate", help="simulate scripted episodes into a dataset")
    p.add_argument("--config", required=True, help="TOML config file")
    add_override(p, "--backend", "sim.backend", "mujoco | drake | warp")
    add_override(p, "--episodes", "generate.episodes", type=int)
    add_override(p, "--first-episode", "generate.first_episode", type=int)
    add_override(p, "--workers", "generate.workers", type=int)
    add_override(p, "--out", "generate.out", "dataset directory")
    add_override(p, "--device", "sim.device", "cpu | cuda[:k]")
    p.add_argument(
        "--truncate",
        action="store_true",
        help="allow fewer --episodes than the directory holds: drop the episodes beyond",
    )
    add_set_option(p)
    p.set_defaults(run=_generate)

    p = sub.add_parser("inspect", help="summarize a dataset")
    p.add_argument("dataset")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    add_verify_option(p)
    p.set_defaults(run=_inspect)


def _generate(args: argparse.Namespace) -> int:
    from sims.generate import generate
    from sims.inspect import format_inspection, inspect_dataset

    cfg = config_from_args(args)
    info = generate(cfg, truncate=args.truncate)  # Ctrl-C, SIGTERM: `drc.cli.main` says so
    print(format_inspection(inspect_dataset(cfg.generate.out, verify=False)))
    print(f"wrote {cfg.generate.out} ({info['counts']['steps']} steps)")
    return 0


def _inspect(args: argparse.Namespace) -> int:
    from sims.inspect import format_inspection, inspect_dataset

    summary = inspect_dataset(args.dataset, verify=not args.no_verify)
    print(json.dumps(summary, indent=1) if args.json else format_inspection(summary))
    return 0
