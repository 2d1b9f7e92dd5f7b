"""Files, safely: reading dataset files (only regular files, never more bytes than a bound, OS
errors as DataError), and writing every file sgprep makes (never through a link, never half a file).

A FIFO, a device or a socket in place of a dataset file would block a reader forever or stream
without end, so a file is opened non-blocking and must be a regular file; an unreadable file or
folder (permission denied, an I/O error) is a :class:`~sgprep.errors.DataError` naming it, so it
costs the frame, the scan or the run it belongs to (docs/reliability.md), never the whole run as a bug.

Every file sgprep writes (shards, the manifest, the card, the report's pages and pictures, exports,
checkpoints, JSON reports, the files of ``sgprep sample``) goes through :func:`replacing`: a target
that is a symbolic link or a folder is refused (an :class:`~sgprep.errors.OutputError`, run-level),
and the bytes go to a fresh temporary name beside it, created with ``O_EXCL`` and ``O_NOFOLLOW`` (so
never an existing file, nor the target of a link someone left there), then renamed over the target:
readers see the old file or the new one, never half of one. Every folder it writes into is made by
:func:`output_folder`: a file or a dangling link where the folder is due, or a link taking it out of
the output folder, is refused the same way.
"""

from __future__ import annotations

import json
import os
import secrets
import stat
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO, Iterator

from sgprep.errors import DataError, MissingFileError, OutputError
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


# -- writing ----------------------------------------------------------------------------------
def fresh_temp(path: Path) -> Path:
    """An unused temporary name beside ``path``: hidden (``.`` first, so pyarrow.dataset skips it)
    and ending ``.tmp`` (so a stage run removes it as stale when a crash leaves it behind)."""
    return path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")


def create_new(path: Path) -> BinaryIO:
    """Open ``path`` for writing only if nothing, not even a symbolic link, is there yet."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0)
    return os.fdopen(os.open(path, flags, 0o666), "wb")  # 0o666: the user's umask decides, as for open()


def refuse_link(path: Path) -> Path:
    """``path``, unless a symbolic link is there (an OutputError): writing through it would change
    its target, and replacing it would drop a link someone made on purpose. Nor a folder: a file is
    due there (``--report DIR``). A command that writes only at its end (a training run) calls it
    first, so that it stops before the work."""
    if Path(path).is_symlink():
        raise OutputError(path, "is a symbolic link", "remove it: sgprep writes this file itself, never through a link")
    if Path(path).is_dir():
        raise OutputError(path, "is a folder, where sgprep writes a file", "name a file (in that folder, or elsewhere)")
    return Path(path)


@contextmanager
def replacing(path: Path) -> Iterator[BinaryIO]:
    """A new file to write that replaces ``path`` when the block ends (its folder created if
    needed); nothing changes on an error. A symbolic link or a folder at ``path`` is refused
    (:func:`refuse_link`)."""
    path = refuse_link(path)
    _make(path.parent, _OWN_FOLDER)
    tmp = fresh_temp(path)
    try:
        with create_new(tmp) as fh:
            yield fh
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` via a temporary file and a rename (:func:`replacing`)."""
    with replacing(path) as fh:
        fh.write(data)


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` (UTF-8) via a temporary file and a rename: readers see the old file or the new one."""
    write_bytes_atomic(path, text.encode())


def write_json_atomic(path: Path, data) -> None:
    """Write ``data`` as sorted, indented JSON, atomically."""
    write_text_atomic(path, json.dumps(data, indent=1, sort_keys=True) + "\n")


def inside(top: Path, folder: Path) -> bool:
    """Whether ``folder`` resolves (symbolic links followed) to ``top`` or a folder inside it: the
    only folders sgprep writes files into or removes files from."""
    return Path(folder).resolve().is_relative_to(Path(top).resolve())


def own_folder(top: Path, folder: Path) -> Path:
    """``folder`` when it lies inside the output folder ``top`` (:func:`inside`); an OutputError
    (run-level) when a symbolic link takes it out: sgprep never writes into, or removes from, a
    folder elsewhere because of what ``--out`` contains."""
    if not inside(top, folder):
        raise OutputError(folder, "is a symbolic link out of --out",
                          "make it a plain folder (to keep the outputs on another disk, link --out itself)")
    return folder


def output_folder(top: str | Path, folder: str | Path | None = None) -> Path:
    """Create ``folder`` (default: the output folder ``top`` itself) with its parents, and return
    it; an OutputError when a file or a dangling link is where it is due, or when a symbolic link
    takes it out of ``top`` (:func:`own_folder`)."""
    top = Path(top)
    folder = top if folder is None else Path(folder)
    _make(folder, "pass --out a folder (it is created if missing)" if folder == top else _OWN_FOLDER)
    return own_folder(top, folder)


_OWN_FOLDER = "remove it: sgprep makes this folder itself"


def _make(folder: Path, fix: str) -> None:
    """``folder`` and its parents created; a file or a dangling link in the way is an OutputError."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError) as err:
        where = Path(err.filename or folder)
        what = "a symbolic link to nothing" if where.is_symlink() else "a file"
        raise OutputError(where, f"is {what}, not a folder", fix) from None
