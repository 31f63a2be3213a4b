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
    checkpoint, unwritable path, a full disk) print one `drc CMD: error: ...` line and return
    2; Ctrl-C returns 130 and SIGTERM 143, each after a line saying what was kept."""
    import signal

    from sims.config import ConfigError
    from sims.diskio import WriteFailed
    from sims.signals import TERMINATED, Terminated, raise_on_sigterm
    from sims.store import DatasetError

    previous = raise_on_sigterm()
    try:
        args = build_parser().parse_args(argv)
        code = int(args.run(args) or 0)
        sys.stdout.flush()  # a closed pipe shows up here, not at interpreter exit
        return code
    except BrokenPipeError:
        _silence_stdout()
        return BROKEN_PIPE
    except KeyboardInterrupt as err:
        term = isinstance(err, Terminated) or getattr(err, "signum", 0) == signal.SIGTERM
        text = str(err) or ("terminated (SIGTERM)" if term else "interrupted")
        print(f"drc {_command(argv)}: {text}", file=sys.stderr)
        return TERMINATED if term else INTERRUPTED
    except (ConfigError, DatasetError, ImportError, ValueError, WriteFailed) as err:
        print(f"drc {args.command}: error: {err}", file=sys.stderr)
        return REFUSED
    except OSError as err:
        where = f" {err.filename}" if err.filename else ""
        print(
            f"drc {args.command}: error: cannot use{where}: {err.strerror or err}",
            file=sys.stderr,
        )
        return REFUSED
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _command(argv: list[str] | None) -> str:
    """The subcommand named in `argv` (sys.argv by default), for messages."""
    words = [a for a in (sys.argv[1:] if argv is None else argv) if not a.startswith("-")]
    return words[0] if words else "(starting)"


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
