"""Files written whole or not at all: the robot half's one atomic writer.

`atomic_open(path)` gives a file to write; when the block ends without an exception, the data
is flushed and fsynced, the file renamed over `path` and the folder fsynced, so after a crash or
a power cut `path` holds either the old file or the whole new one, never a part. On an exception
the temporary file is removed and `path` is untouched. The temporary file is made next to
`path` (a rename is atomic only within one file system) with O_CREAT | O_EXCL, so it is never
someone else's file, and with mode 0o666 as open() would: the kernel applies the umask (no
umask() call, which would change it for every thread). mkstemp's 0600 would make a model file
or a log unreadable to the robot's other users.

Lives in `hal/`, the lowest room both `estimator` (the model file) and `scarabd` (its command
line outputs, the calibration's log and summary) may import (DESIGN section 3; `gait` is
geometry with numpy only); it is the standard library alone.
"""
from __future__ import annotations

import errno
import os
import secrets
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Iterator

TEMP_SUFFIX = ".tmp"
_CREATE_TRIES = 16
# A folder that cannot be opened or fsynced (some file systems, a folder we may write but not
# read): the rename is done and stays; only its durability across a power cut is the OS's.
_NO_DIR_SYNC = {errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EACCES, errno.EPERM}


def temp_path(path: Path) -> Path:
    """A fresh name for the temporary file of `path`, beside it: `.NAME.PID.RANDOM.tmp`."""
    return path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}{TEMP_SUFFIX}"


def _create(path: Path, mode: int) -> tuple[int, Path]:
    for _ in range(_CREATE_TRIES):
        tmp = temp_path(path)
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), mode), tmp
        except FileExistsError:
            continue
    raise FileExistsError(errno.EEXIST, f"no free temporary name beside {path}")


def fsync_directory(directory: Path) -> None:
    """Make a rename in `directory` durable (best effort where the folder cannot be synced)."""
    try:
        fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError as exc:
        if exc.errno in _NO_DIR_SYNC:
            return
        raise
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno not in _NO_DIR_SYNC:
            raise
    finally:
        os.close(fd)


@contextmanager
def atomic_open(path: str | os.PathLike, text: bool = False, *, encoding: str = "utf-8",
                mode: int = 0o666) -> Iterator[IO]:
    """Write `path` atomically: `with atomic_open(p) as f: f.write(b"...")` (binary), or
    `atomic_open(p, text=True)` for text (utf-8, "\\n" line ends as written). `mode` before the
    umask. A folder that does not exist raises FileNotFoundError, before anything is written."""
    path = Path(path)
    fd, tmp = _create(path, mode)
    try:
        f = os.fdopen(fd, "w", encoding=encoding, newline="") if text else os.fdopen(fd, "wb")
    except BaseException:
        os.close(fd)
        os.unlink(tmp)
        raise
    try:
        with f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    fsync_directory(path.parent)


def write_bytes_atomic(path: str | os.PathLike, data: bytes, *, mode: int = 0o666) -> None:
    with atomic_open(path, mode=mode) as f:
        f.write(data)


def write_text_atomic(path: str | os.PathLike, text: str, *, encoding: str = "utf-8", mode: int = 0o666) -> None:
    with atomic_open(path, text=True, encoding=encoding, mode=mode) as f:
        f.write(text)
