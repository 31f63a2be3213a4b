"""Who may write and who reads a dataset directory: one writer or any number of readers.

`DIR/.drc-lock` is locked with `fcntl.flock`: exclusively by the one writer
(`DatasetLock`, held by `drc generate` for its whole run), shared by every verifying reader
(`ReaderLock`, held by `sims.store.Dataset` while it is open). The kernel drops a lock when
its process exits or dies, even after `kill -9`. So a writer is refused while a reader
reads (naming the readers), and a reader while a writer writes (naming the writer).

The writer writes who it is into the lock file — pid, host, command, start time and a
random `token` — and every process that writes files of the dataset on its behalf (its
pool workers) is given the token: `LockOwner.check()`, called before each rename into the
dataset, refuses unless the directory's lock is still held and still carries that token.
A worker orphaned by a parent killed with `kill -9`, or a run whose directory was deleted
and locked again by another run, so writes nothing into it. Each reader registers itself
in `DIR/.drc-readers/` (best effort: a read-only dataset is read unregistered), so that a
refused writer can name it.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import secrets
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

LOCK_NAME = ".drc-lock"
READERS_DIR = ".drc-readers"
HOLDER_BYTES = 4096
"""Most bytes read from a lock or reader file (its JSON is ~200 B)."""


class DatasetError(RuntimeError):
    """A dataset or shard that cannot be used as it is; the message says why and what to do."""


class LockError(DatasetError):
    """A lock that cannot be taken or is no longer held; the message names the holder."""


_HELD: dict[str, str] = {}
"""Dataset directories whose write lock this process holds, with its token."""


def _key(root: Path) -> str:
    return str(Path(root).resolve())


def _identity(**extra: Any) -> dict[str, Any]:
    return {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "command": " ".join(["drc", *sys.argv[1:]]),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        **extra,
    }


def _read_holder(fd: int) -> dict[str, Any] | None:
    try:
        h = json.loads(os.pread(fd, HOLDER_BYTES, 0).decode(errors="replace"))
    except (OSError, ValueError):
        return None
    return h if isinstance(h, dict) else None


def holder_text(h: dict[str, Any] | None) -> str:
    """'pid P on HOST (`COMMAND`, started T)' from a lock or reader file's JSON."""
    try:
        return f"pid {h['pid']} on {h['host']} (`{h['command']}`, started {h['started']})"
    except (KeyError, TypeError):
        return "another process"


def _try_flock(fd: int, how: int) -> bool:
    try:
        fcntl.flock(fd, how | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


class DatasetLock:
    """Exclusive lock on a dataset directory for one writer (see the module docstring);
    creates the directory. A second writer is refused with who holds it; so is a writer
    while readers read, naming them. `owner` is what the writer's helpers check."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.path = self.root / LOCK_NAME
        self.fd: int | None = None
        self.token = ""

    def __enter__(self) -> DatasetLock:
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise LockError(
                f"cannot create the dataset directory {self.root} ({err.strerror}: "
                f"{err.filename}); choose a writable directory (--out / generate.out)"
            ) from None
        if not _try_flock(fd, fcntl.LOCK_EX):
            _release_own_readers(self.root)
            if not _try_flock(fd, fcntl.LOCK_EX):
                message = self._refusal(fd)
                os.close(fd)
                raise LockError(message)
        self.token = secrets.token_hex(8)
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(_identity(token=self.token)).encode(), 0)
        os.fsync(fd)
        self.fd = fd
        _HELD[_key(self.root)] = self.token
        _sweep_stale_readers(self.root)
        return self

    def _refusal(self, fd: int) -> str:
        if _try_flock(fd, fcntl.LOCK_SH):  # only readers hold it
            fcntl.flock(fd, fcntl.LOCK_UN)
            names = live_readers(self.root)
            who = "; ".join(names) if names else "a process that is not registered"
            return (
                f"{self.root} is being read by {who}: a writer would change the shards "
                "under it; wait for it to finish, or write to another --out"
            )
        return (
            f"{self.root} is locked by another writer: {holder_text(_read_holder(fd))}; wait "
            "for it to finish (a later run resumes what it leaves), or write to another --out"
        )

    @property
    def owner(self) -> LockOwner:
        return LockOwner(str(self.root), self.token)

    def check(self) -> None:
        """Refuse (LockError) unless this lock still guards the directory: its lock file is
        the one locked here (not deleted, not replaced by another run's)."""
        try:
            here, there = os.fstat(self.fd), os.stat(self.path)
        except (OSError, TypeError):
            here = there = None
        if here is None or (here.st_dev, here.st_ino) != (there.st_dev, there.st_ino):
            raise LockError(
                f"{self.root} was deleted or replaced while this run wrote it (its lock file "
                f"{self.path} is not the one this run locked); nothing more is written there"
            )

    def __exit__(self, *exc: Any) -> None:
        if self.fd is None:
            return
        _HELD.pop(_key(self.root), None)
        with contextlib.suppress(OSError):
            self.check()
            os.ftruncate(self.fd, 0)
        fcntl.flock(self.fd, fcntl.LOCK_UN)
        os.close(self.fd)
        self.fd = None


@dataclass(frozen=True)
class LockOwner:
    """What a helper process of the writer needs to check that the writer still holds the
    directory's lock (picklable): the directory and the writer's token."""

    root: str
    token: str

    def check(self) -> None:
        """Refuse (LockError) unless `root`'s lock is held and carries `token`."""
        path = Path(self.root) / LOCK_NAME
        try:
            fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
        except OSError:
            raise LockError(self._lost("its lock file is gone")) from None
        try:
            if _try_flock(fd, fcntl.LOCK_SH):  # nobody holds it exclusively: no writer
                raise LockError(self._lost("no writer holds its lock"))
            h = _read_holder(fd)
            if not h or h.get("token") != self.token:
                raise LockError(self._lost(f"its lock is held by {holder_text(h)}"))
        finally:
            os.close(fd)

    def _lost(self, why: str) -> str:
        return (
            f"{self.root}: the run this process writes for no longer holds the directory "
            f"({why}); nothing is written there"
        )


def writer_of(root: str | Path) -> str | None:
    """Who holds the write lock of dataset `root` (None: no writer, or this process)."""
    root = Path(root)
    if _key(root) in _HELD:
        return None
    try:
        fd = os.open(root / LOCK_NAME, os.O_RDONLY | os.O_NONBLOCK)
    except OSError:
        return None
    try:
        if _try_flock(fd, fcntl.LOCK_SH):
            return None
        return holder_text(_read_holder(fd))
    finally:
        os.close(fd)  # closing releases a shared lock taken above


_READERS: dict[str, list[ReaderLock]] = {}
"""This process's open reader locks, by dataset directory."""


class ReaderLock:
    """A shared lock on a dataset directory while it is read, and the reader's entry in
    `DIR/.drc-readers/`. Refused (LockError) while a writer holds the directory, naming it;
    a directory without a lock file that cannot be created is read unlocked. `release()`
    (or garbage collection, or the process's end) lets writers in again."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.fd: int | None = None
        self.entry: Path | None = None
        self.entry_fd: int | None = None
        if _key(self.root) in _HELD:  # this process writes it
            return
        self.fd = self._open()
        if self.fd is None:
            return
        if not _try_flock(self.fd, fcntl.LOCK_SH):
            text = holder_text(_read_holder(self.fd))
            os.close(self.fd)
            self.fd = None
            raise LockError(
                f"{self.root} is being written by {text}: wait until it finishes, then read "
                "it (or pass --no-verify to read it as it is now)"
            )
        self._register()
        _READERS.setdefault(_key(self.root), []).append(self)

    def _open(self) -> int | None:
        path = self.root / LOCK_NAME
        for flags in (os.O_RDONLY, os.O_RDWR | os.O_CREAT):
            with contextlib.suppress(OSError):
                return os.open(path, flags | os.O_NONBLOCK, 0o644)
        return None

    def _register(self) -> None:
        """Best effort: a file naming this reader, locked by it while it lives."""
        folder = self.root / READERS_DIR
        entry = folder / f"{os.getpid()}-{secrets.token_hex(4)}.json"
        try:
            folder.mkdir(exist_ok=True)
            fd = os.open(entry, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
        except OSError:
            return
        fcntl.flock(fd, fcntl.LOCK_EX)
        with contextlib.suppress(OSError):
            os.pwrite(fd, json.dumps(_identity()).encode(), 0)
        self.entry, self.entry_fd = entry, fd

    @property
    def locked(self) -> bool:
        return self.fd is not None

    def release(self) -> None:
        if self.entry_fd is not None:
            with contextlib.suppress(OSError):
                self.entry.unlink()
            os.close(self.entry_fd)
            self.entry_fd = None
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None
            mine = _READERS.get(_key(self.root), [])
            if self in mine:
                mine.remove(self)

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.release()


def _release_own_readers(root: Path) -> None:
    """Let this process write a directory it also reads: its own reader locks are dropped
    (its readers still check every shard's identity as they open it)."""
    for reader in list(_READERS.get(_key(root), [])):
        reader.release()


def live_readers(root: str | Path) -> list[str]:
    """Who reads `root` now, from the registered readers whose entry is still locked."""
    names = []
    folder = Path(root) / READERS_DIR
    for entry in sorted(folder.glob("*.json")) if folder.is_dir() else []:
        try:
            fd = os.open(entry, os.O_RDONLY | os.O_NONBLOCK)
        except OSError:
            continue
        try:
            if not _try_flock(fd, fcntl.LOCK_SH):
                names.append(holder_text(_read_holder(fd)))
        finally:
            os.close(fd)
    return names


def _sweep_stale_readers(root: Path) -> None:
    """Remove the entries of readers that are gone (the writer holds the lock: none is
    live)."""
    folder = root / READERS_DIR
    if folder.is_dir():
        for entry in folder.glob("*.json"):
            with contextlib.suppress(OSError):
                entry.unlink()
