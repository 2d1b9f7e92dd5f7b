"""The output root (``--out``): created if needed, checked writable, and locked so that two runs
never write into it at once (docs/reliability.md).
"""

from __future__ import annotations

import fcntl
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from sgprep.errors import DataError

LOCK_FILE = ".sgprep.lock"


def prepare(out: Path) -> Path:
    """Create ``out`` (and its parents) and check that files can be written in it."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DataError(out, "is a file, not a folder", "pass --out a folder (it is created if missing)")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".sgprep-write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise DataError(out, f"is not writable ({err.strerror})", "pass --out a folder you can write to") from None
    return out


@contextmanager
def locked(out: Path) -> Iterator[Path]:
    """Hold ``OUT/.sgprep.lock`` for the duration of a stage; a second run on the same ``out`` is
    refused at once (the lock dies with its process, so a crash never leaves it held)."""
    out = prepare(out)
    with open(out / LOCK_FILE, "a+") as fh:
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
