"""Reading dataset files safely: only regular files, never more bytes than a bound, OS errors as DataError.

A FIFO, a device or a socket in place of a dataset file would block a reader forever or stream
without end, so a file is opened non-blocking and must be a regular file; an unreadable file or
folder (permission denied, an I/O error) is a :class:`~sgprep.errors.DataError` naming it, so it
costs the frame, the scan or the run it belongs to (docs/reliability.md), never the whole run as a bug.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from sgprep.errors import DataError, MissingFileError
from sgprep.io.images import HEADER_BYTES, encoded_size_bound

#: Text files of a frame stream (``_info.txt``, a pose) hold a few hundred bytes.
TEXT_LIMIT = 1 << 20

_PERMISSIONS = "check its permissions (the user running sgprep must be able to read it)"


def os_problem(path: str | Path, err: OSError) -> DataError:
    """The DataError for an OS error met reading ``path`` (its own file name when it has one)."""
    return DataError(err.filename or path, f"cannot be read ({err.strerror or err})", _PERMISSIONS)


def size_bound(name: str, head: bytes) -> int:
    """The most bytes a frame file ``name`` (an image, or a small text file) can hold, from its first
    :data:`~sgprep.io.images.HEADER_BYTES` ``head``: what its image header says, or
    :data:`TEXT_LIMIT`. Raises ``ValueError`` when an image's header is unreadable."""
    return TEXT_LIMIT if name.endswith(".txt") else encoded_size_bound(head)


def check_size(path: str | Path, size: int, head: bytes, fix: str) -> None:
    """DataError when a frame file of ``size`` bytes (its first bytes ``head``) holds more than
    :func:`size_bound` allows; a file that fits in ``head`` is read already and needs no bound."""
    if size <= len(head):
        return
    try:
        bound = size_bound(str(path), head)
    except ValueError as err:
        raise DataError(path, f"holds {size} bytes and its header is unreadable ({err})", fix) from None
    if size > bound:
        raise DataError(path, f"holds {size} bytes, more than its header allows ({bound}): corrupt, or a "
                        "decompression bomb", fix)


def read_regular(path: str | Path, fix: str = "re-download it", bounded: bool = False) -> bytes:
    """The bytes of the regular file ``path`` (``bounded``: a frame file, refused when larger than
    :func:`size_bound` says, before it is read whole).

    Raises :class:`MissingFileError` when absent, and :class:`DataError` when it is not a regular file
    (a FIFO, a device, a folder), when it is too large, or when the OS refuses it.
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise MissingFileError(path, fix) from None
    except OSError as err:
        raise os_problem(path, err) from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise DataError(path, "is not a regular file (a FIFO, device or folder)", "replace it with the real file")
        os.set_blocking(fd, True)
        with os.fdopen(fd, "rb", closefd=False) as fh:
            head = fh.read(HEADER_BYTES) if bounded else b""
            if bounded:
                check_size(path, info.st_size, head, fix)
            return head + fh.read()
    except OSError as err:
        raise os_problem(path, err) from None
    finally:
        os.close(fd)


def open_folder(path: Path) -> Path:
    """``path`` when it is a folder sgprep can list and enter; DataError when the OS refuses it."""
    try:
        with os.scandir(path) as entries:
            next(entries, None)
    except FileNotFoundError:
        return path  # absence is reported by whoever needs the folder's files
    except OSError as err:
        raise os_problem(path, err) from None
    return path
