"""The `drc` command. Simulators, torch and solvers are imported only by the subcommand that
needs them."""

from __future__ import annotations

import argparse
import importlib
import sys

from drc.commands import MODULES
from drc.options import BROKEN_PIPE, INTERRUPTED, REFUSED


def build_parser() -> argparse.ArgumentParser:
    """The parser of every subcommand (each module of `drc.commands` registers its own)."""
    parser = argparse.ArgumentParser(prog="drc", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    for name in MODULES:
        importlib.import_module(f"drc.commands.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one `drc` command; returns its exit status. Refusals (bad config, dataset,
    checkpoint, unwritable path) print one `drc CMD: error: ...` line and return 2."""
    from sims.config import ConfigError
    from sims.store import DatasetError

    args = build_parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # what a run records as its command
    try:
        code = int(args.run(args) or 0)
        sys.stdout.flush()  # a closed pipe shows up here, not at interpreter exit
        return code
    except BrokenPipeError:
        _silence_stdout()
        return BROKEN_PIPE
    except KeyboardInterrupt:
        print(f"drc {args.command}: interrupted", file=sys.stderr)
        return INTERRUPTED
    except (ConfigError, DatasetError, ImportError, ValueError) as err:
        print(f"drc {args.command}: error: {err}", file=sys.stderr)
        return REFUSED
    except OSError as err:
        where = f" {err.filename}" if err.filename else ""
        print(
            f"drc {args.command}: error: cannot use{where}: {err.strerror or err}",
            file=sys.stderr,
        )
        return REFUSED


def _silence_stdout() -> None:
    """Point stdout at /dev/null so the interpreter's final flush does not fail again."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


if __name__ == "__main__":
    sys.exit(main())
