"""The `drc` command. Simulators, torch and solvers are imported only by the subcommand that
needs them."""

from __future__ import annotations

import argparse
import importlib
import sys
import threading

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
    previous_hook = threading.excepthook
    threading.excepthook = _quiet_thread_oserror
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
        print(f"drc {args.command}: error: {_oserror_text(err)}", file=sys.stderr)
        return REFUSED
    finally:
        threading.excepthook = previous_hook
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _oserror_text(err: OSError) -> str:
    """One line for an OSError that reached the entry point: the file, and for a full disk
    the space left (`sims.diskio.write_failed`)."""
    import errno

    from sims.diskio import write_failed

    filename = err.filename or next(
        (e.filename for e in reversed(_THREAD_OSERRORS) if e.errno == err.errno), None
    )  # a background writer's error names the file where the main thread's copy does not
    if err.errno in (errno.ENOSPC, errno.EDQUOT) and filename:
        return str(write_failed(filename, None, err))
    where = f" {filename}" if filename else ""
    return f"cannot use{where}: {err.strerror or err}"


_THREAD_OSERRORS: list[OSError] = []
"""OSErrors of background threads of this command (see `_quiet_thread_oserror`)."""


def _quiet_thread_oserror(args: threading.ExceptHookArgs) -> None:
    """A background writer's OSError (TensorBoard's event writer on a full disk) is not
    printed as a traceback: the main thread meets the same error and says it in one line."""
    if isinstance(args.exc_value, OSError):
        _THREAD_OSERRORS.append(args.exc_value)
    else:
        threading.__excepthook__(args)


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
