"""Exclusive locks on output files and folders, so that two runs never write one output.

The lock is the kernel's (``fcntl.flock`` on an open descriptor): it is released when
the process ends, however it ends (``kill -9`` included), so a crashed run never leaves
a stale lock behind, and no lock file has to be created or removed.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path
from typing import IO


class InUseError(ValueError):
    """Another run holds the lock on an output (exit status 2 on the command line)."""


def lock(f: IO | int, what: str | os.PathLike) -> None:
    """Take the exclusive lock on the open file ``f`` without waiting; raise
    :class:`InUseError` naming ``what`` if another process holds it."""
    fd = f if isinstance(f, int) else f.fileno()
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
        if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            raise InUseError(
                f"{what}: in use by another run (it holds the lock); wait for that run to "
                "end, or choose another output"
            ) from None
        raise


@contextlib.contextmanager
def locked_folder(path: str | os.PathLike) -> Iterator[Path]:
    """Hold the exclusive lock on the folder ``path`` (which must exist) for the block."""
    path = Path(path)
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        lock(fd, path)
        yield path
    finally:
        os.close(fd)
