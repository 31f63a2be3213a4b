"""The `drc` command. Each package registers its own subcommands; simulators, torch and
solvers are imported only by the subcommand that needs them."""

from __future__ import annotations

import argparse
import importlib
import sys

COMMAND_MODULES = ("sims.cli", "contactqp.cli", "learning.cli", "crossval.cli", "drc.quickstart")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="drc", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from sims.config import ConfigError
    from sims.store import DatasetError

    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except (ConfigError, DatasetError, ImportError, ValueError) as err:
        print(f"drc {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
