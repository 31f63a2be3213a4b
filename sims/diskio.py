"""Safe file I/O shared by every layer: atomic writes that fail with one clear message, and
bounded reads that open only regular files.

Writes (`write_bytes`): the whole content is built in memory first, written to a temporary
file named after this process in the target's directory, flushed to disk (`fsync`) and
renamed into place, so a reader finds the old file or the new one, never a part. Any OSError
(a full disk above all) becomes `WriteFailed`, whose message names the file, the bytes it
needed and the space left; the temporary file is removed.

Reads (`open_regular`, `read_bytes`, `loads_json`): a file is opened only if it is a regular
file (not a FIFO, a device or a directory; a symlink only where its target stays inside the
directory the caller names), read only up to a size limit, and JSON is refused beyond
`MAX_JSON_DEPTH` levels of nesting, before anything parses or allocates by what it says.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import shutil
import stat
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

MAX_JSON_DEPTH = 64
"""Deepest nesting of arrays and objects accepted in a JSON file drc reads (its own
manifests nest 6 deep; past ~1000 Python's parser itself fails)."""
HASH_BLOCK = 1 << 20
"""Bytes read per call while hashing (B)."""


class WriteFailed(RuntimeError):
    """A file that could not be written (full disk, no permission, ...); the message names
    the file, the bytes needed and what to do. Nothing partial is left under its name."""


class UnsafeFile(ValueError):
    """A file that is not read: not a regular file, a symlink out of its directory, or
    larger or more deeply nested than allowed; the message names the file and the limit."""


def human_bytes(n: float) -> str:
    """`n` bytes as a short text (B, kB, MB, GB, TB; powers of 1000)."""
    for unit in ("B", "kB", "MB", "GB"):
        if abs(n) < 1000:
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"


def free_bytes(path: str | Path) -> int | None:
    """Bytes free on the file system of `path` or of its nearest existing parent."""
    probe = Path(path).absolute()
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    try:
        return shutil.disk_usage(probe).free
    except OSError:
        return None


def free_space_note(path: str | Path, lead: str = ", ") -> str:
    """`lead` and "<n> free there" for the file system of `path` (`free_bytes`), to end a
    WriteFailed's account; empty when the free space cannot be read."""
    free = free_bytes(path)
    return f"{lead}{human_bytes(free)} free there" if free is not None else ""


def write_failed(path: str | Path, needed: int | None, err: OSError) -> WriteFailed:
    """The WriteFailed of a write of `needed` bytes (None: unknown) to `path` that raised
    `err`."""
    what = err.strerror or str(err)
    size = f"; it needs {human_bytes(needed)}" if needed is not None else ""
    left = free_space_note(path)
    if err.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        todo = "free space (or choose another output) and run the same command again"
    elif err.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        todo = "choose a writable output"
    else:
        todo = "check the disk and run the same command again"
    return WriteFailed(f"cannot write {path} ({what}){size}{left}: {todo}; nothing partial kept")


def temporary_name(path: Path) -> Path:
    """The temporary file a write of `path` goes through: in its directory, named after this
    process (concurrent writers never share one), ending in `.tmp`."""
    return path.with_name(f"{path.name}.{os.getpid()}.tmp")


def write_bytes(
    path: str | Path, data: bytes, before_rename: Callable[[], None] | None = None
) -> Path:
    """Write `data` to `path` atomically and durably (temporary file, fsync, rename, fsync of
    the directory); creates the directory. `before_rename` runs last, before the rename
    (e.g. a check that this process still holds a lock): what it raises keeps the old file.
    Raises WriteFailed on any OSError, leaving no temporary file."""
    path = Path(path)
    tmp = temporary_name(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]
            os.fsync(fd)
        finally:
            os.close(fd)
        if before_rename is not None:
            before_rename()
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except OSError as err:
        _remove(tmp)
        raise write_failed(path, len(data), err) from None
    except BaseException:
        _remove(tmp)
        raise
    return path


def _fsync_dir(directory: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _remove(path: Path) -> None:
    with contextlib.suppress(OSError):
        path.unlink(missing_ok=True)


def check_regular(path: str | Path, root: str | Path | None = None, what: str = "file") -> None:
    """Refuse `path` unless it is a regular file (following symlinks) and, with `root`,
    resolves to a place inside `root` (no symlink out of a dataset)."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError as err:
        raise UnsafeFile(f"{what} {path} cannot be read ({err.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        raise UnsafeFile(
            f"{what} {path} is {_kind(st.st_mode)}, not a regular file; only regular files are read"
        )
    if root is not None and path.is_symlink():
        target, inside = path.resolve(), Path(root).resolve()
        if inside not in target.parents:
            raise UnsafeFile(
                f"{what} {path} is a symlink out of {root} (to {target}); a dataset's files "
                "must lie inside it: copy the file in instead"
            )


def _kind(mode: int) -> str:
    for test, name in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def open_regular(
    path: str | Path, root: str | Path | None = None, what: str = "file"
) -> tuple[int, os.stat_result]:
    """(fd, stat) of `path` opened for reading, refused (UnsafeFile) unless it is a regular
    file (see `check_regular`). Opened non-blocking, so a FIFO put in its place cannot hang
    the open, and checked again on the open descriptor."""
    check_regular(path, root, what)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as err:
        raise UnsafeFile(f"{what} {path} cannot be read ({err.strerror})") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise UnsafeFile(f"{what} {path} is {_kind(st.st_mode)}, not a regular file")
    os.set_blocking(fd, True)
    return fd, st


def read_bytes(
    path: str | Path, limit: int, root: str | Path | None = None, what: str = "file"
) -> bytes:
    """The content of regular file `path`, refused if larger than `limit` bytes."""
    fd, st = open_regular(path, root, what)
    try:
        if st.st_size > limit:
            raise UnsafeFile(
                f"{what} {path} is {human_bytes(st.st_size)}, more than the "
                f"{human_bytes(limit)} such a file can hold: it is not one drc wrote"
            )
        return _read_exactly(fd, st.st_size, path)
    finally:
        os.close(fd)


def read_blocks(fd: int, size: int, shrank: str) -> Iterator[bytes]:
    """Exactly `size` bytes of `fd` in blocks of at most HASH_BLOCK; UnsafeFile(`shrank`) if
    the file ends first (a file that grows meanwhile is not read on for ever)."""
    left = size
    while left > 0:
        block = os.read(fd, min(left, HASH_BLOCK))
        if not block:
            raise UnsafeFile(shrank)
        yield block
        left -= len(block)


def _read_exactly(fd: int, size: int, path: str | Path) -> bytes:
    return b"".join(read_blocks(fd, size, f"{path} shrank while it was read (being written?)"))


def sha256_regular(path: str | Path, root: str | Path | None = None, what: str = "file") -> str:
    """SHA-256 of regular file `path`: exactly the bytes its size says when opened (a file
    that grows meanwhile is not read on for ever)."""
    fd, st = open_regular(path, root, what)
    try:
        h = hashlib.sha256()
        for block in read_blocks(
            fd, st.st_size, f"{what} {path} shrank while it was hashed (being written?)"
        ):
            h.update(block)
        return h.hexdigest()
    finally:
        os.close(fd)


def json_depth(value: Any) -> int:
    """Nesting depth of arrays and objects in a JSON value (a scalar: 0), without recursion."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        node, depth = stack.pop()
        if isinstance(node, dict):
            children = node.values()
        elif isinstance(node, list):
            children = node
        else:
            continue
        deepest = max(deepest, depth)
        stack.extend((c, depth + 1) for c in children if isinstance(c, dict | list))
    return deepest


def loads_json(text: str | bytes, where: str | Path, max_depth: int = MAX_JSON_DEPTH) -> Any:
    """Parse JSON read from `where`; ValueError (UnsafeFile) naming it if it is not JSON or
    nests deeper than `max_depth`."""
    try:
        value = json.loads(text)
    except RecursionError:
        raise UnsafeFile(
            f"{where} nests arrays or objects too deeply to parse (more than {max_depth} "
            "levels allowed): it is not a file drc wrote"
        ) from None
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise UnsafeFile(f"{where} is not valid JSON ({err})") from None
    depth = json_depth(value)
    if depth > max_depth:
        raise UnsafeFile(
            f"{where} nests arrays or objects {depth} levels deep, more than the "
            f"{max_depth} allowed: it is not a file drc wrote"
        )
    return value


def read_json(
    path: str | Path,
    limit: int,
    root: str | Path | None = None,
    what: str = "file",
    max_depth: int = MAX_JSON_DEPTH,
) -> Any:
    """JSON from regular file `path` (at most `limit` bytes, `max_depth` levels)."""
    return loads_json(read_bytes(path, limit, root, what), path, max_depth)
