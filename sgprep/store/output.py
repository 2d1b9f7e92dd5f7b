"""The output root (``--out``): created if needed, checked writable, and locked so that two runs
never write into it at once (docs/reliability.md).
"""

from __future__ import annotations

import fcntl
import os
import stat
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from sgprep.errors import DataError
from sgprep.io.files import create_new, fresh_temp, output_folder

LOCK_FILE = ".sgprep.lock"


def prepare(out: Path) -> Path:
    """Create ``out`` (and its parents) and check that files can be written in it."""
    out = output_folder(out)  # a file or a dangling link there is refused, naming it
    try:
        probe = fresh_temp(out / ".sgprep-write-test")
        create_new(probe).close()
        probe.unlink()
    except OSError as err:
        raise DataError(out, f"is not writable ({err.strerror})", "pass --out a folder you can write to") from None
    return out


@contextmanager
def locked(out: Path) -> Iterator[Path]:
    """Hold ``OUT/.sgprep.lock`` for the duration of a stage; a second run on the same ``out`` is
    refused at once (the lock dies with its process, so a crash never leaves it held)."""
    out = prepare(out)
    with _open_lock(out / LOCK_FILE) as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "another process"
            raise DataError(out, f"is in use by another sgprep run ({holder})",
                            "wait for it to finish, or pass another --out") from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()}\n")
        fh.flush()
        try:
            yield out
        finally:
            fh.seek(0)
            fh.truncate()
            fcntl.flock(fh, fcntl.LOCK_UN)


def _open_lock(path: Path):
    """The lock file, opened without following a symbolic link (one left there would make sgprep
    truncate its target) and only when it is a regular file (a FIFO would block)."""
    flags = os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags, 0o666)
    except OSError as err:
        if path.is_symlink():
            raise DataError(path, "is a symbolic link", "remove it: sgprep creates its lock file itself") from None
        raise DataError(path, f"cannot be opened ({err.strerror})", "remove it, or pass another --out") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise DataError(path, "is not a regular file", "remove it: sgprep creates its lock file itself")
    return os.fdopen(fd, "r+")
