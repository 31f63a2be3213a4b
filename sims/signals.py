"""Process lifetime: SIGTERM as an exception, and worker processes that die with their parent.

`Terminated` is raised for SIGTERM where `raise_on_sigterm()` is installed (the `drc` entry
point installs it), so a terminated command stops where Ctrl-C would — keeping what is
finished, saying so, and exiting 143 (128 + SIGTERM). `die_with_parent(pid)`, called first
in a worker process, makes the kernel kill the worker when its parent dies (Linux:
`prctl(PR_SET_PDEATHSIG, SIGKILL)`; elsewhere a thread that watches the parent's pid), so no
worker outlives a parent killed with `kill -9`. `signals_deferred()` holds Ctrl-C and
SIGTERM back while files that must change together are written.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

TERMINATED = 143
"""Exit status after SIGTERM (128 + 15)."""
PR_SET_PDEATHSIG = 1
"""prctl(2) option: the signal this process gets when its parent thread exits."""
WATCH_PERIOD_S = 0.5
"""How often the fallback watchdog looks at the parent's pid (s)."""
DEFERRED_SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""The signals `signals_deferred` holds back."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C's KeyboardInterrupt (every clean-up that Ctrl-C runs runs
    for it too); `drc` exits 143 after it."""


def raise_on_sigterm() -> Any:
    """Make SIGTERM raise Terminated in the main thread; returns the previous handler (None
    outside the main thread, where signals cannot be handled)."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum: int, frame: Any) -> None:
        raise Terminated

    return signal.signal(signal.SIGTERM, handler)


def die_with_parent(parent_pid: int) -> None:
    """Kill this process (SIGKILL) as soon as process `parent_pid`, its parent, dies; if it
    is already gone, exit now."""
    armed = False
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            armed = libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0
        except (OSError, AttributeError):
            armed = False
    if os.getppid() != parent_pid:  # died before the signal was armed: we are orphaned
        os._exit(1)
    if not armed:
        threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()


def _watch_parent(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(WATCH_PERIOD_S)
    os.kill(os.getpid(), signal.SIGKILL)


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back while the block runs (e.g. writing two files that must
    change together) and deliver the first that came once it is done. Python-level: the
    handlers are swapped, since a signal blocked in one thread still reaches another. Outside
    the main thread it changes nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    came: list[int] = []
    previous = {s: signal.signal(s, lambda n, f: came.append(n)) for s in DEFERRED_SIGNALS}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        if came:
            signal.raise_signal(came[0])
