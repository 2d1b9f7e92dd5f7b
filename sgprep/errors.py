"""The one exception type for bad input data, and the faults of the machine that read like it.

Every reader raises :class:`DataError` with the offending file, what is wrong with it and what
the user can do, so the CLI can print a single line instead of a traceback. A missing optional
package (:func:`missing_extra`) and a full, read-only or forbidden disk (:func:`environment_fault`)
become the same kind of line: they are the user's to fix, not bugs.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path


class DataError(Exception):
    """A dataset file is missing, truncated or inconsistent.

    Args:
        path: the file (or folder) at fault.
        problem: what is wrong, e.g. ``"has 83385 vertices, the OBJ has 83384"``.
        fix: what to do about it, e.g. ``"re-download the scan"``.
    """

    def __init__(self, path: str | Path, problem: str, fix: str = ""):
        self.path = Path(path)
        self.problem = problem
        self.fix = fix
        super().__init__(str(self))

    def __str__(self) -> str:
        text = f"{self.path}: {self.problem}"
        return f"{text}. {self.fix}" if self.fix else text

    def __reduce__(self):  # raised in a worker process, it travels back pickled: rebuild it from its fields
        return _rebuild, (type(self), self.path, self.problem, self.fix)


def _rebuild(cls, path, problem, fix):
    err = cls.__new__(cls)
    DataError.__init__(err, path, problem, fix)
    return err


class OutputError(DataError):
    """A fault of the output folder or an output file (a symbolic link where sgprep writes, a disk
    that refuses a write): run-level wherever it is raised, inside a scan too, since every later
    scan would meet it alike (docs/reliability.md)."""


class MissingFileError(DataError):
    """A file the layout requires is absent (a kind of :class:`DataError`, so readers and checks can
    tell "missing" from "unreadable")."""

    def __init__(self, path: str | Path, fix: str = ""):
        super().__init__(path, "is missing", fix)

#: optional packages → the extra of pyproject.toml that installs them
EXTRAS = {"torch": "train", "dask": "dask", "distributed": "dask", "ray": "ray", "matplotlib": "viz",
          "trimesh": "viz", "transformers": "features", "safetensors": "features", "faiss": "baselines",
          "av": "scannetpp", "lz4": "scannetpp"}
#: PyTorch's own CPU-only install line (pytorch.org, "Start Locally"), given before an extra that
#: pulls torch: a plain pip install takes the CUDA build and its packages, GBs a CPU machine never uses
TORCH_CPU = "pip install torch --index-url https://download.pytorch.org/whl/cpu"


def install_hint(extra: str) -> str:
    """How to install ``extra``; for one that needs torch, the CPU-only torch line first."""
    torch = f"{TORCH_CPU} (CPU only), then " if extra in ("train", "features") else ""
    return f"{torch}pip install 'sgprep[{extra}]'"


def missing_extra(err: BaseException) -> DataError | None:
    """The one-line error for an optional dependency that is not installed, found in ``err`` or the
    exceptions it was raised from; None when no optional package is missing (then it is a bug)."""
    while err is not None:
        name = (getattr(err, "name", None) or "").partition(".")[0] if isinstance(err, ImportError) else ""
        if name in EXTRAS:
            return DataError(name, "is not installed", install_hint(EXTRAS[name]))
        err = err.__cause__ or err.__context__
    return None


#: faults of the machine, not of sgprep or of the data (docs/reliability.md, run-level): errno → fix
ENVIRONMENT = {errno.ENOSPC: "free space on that disk, or pass --out another one",
               errno.EDQUOT: "free space within your quota, or pass --out another disk",
               errno.EROFS: "pass --out a folder on a writable file system",
               errno.EACCES: "give your user access to it, or pass another path",
               errno.EPERM: "give your user access to it, or pass another path",
               errno.EPIPE: "the program reading sgprep's output closed it early",
               errno.EMFILE: "raise the open-file limit (ulimit -n) or lower --jobs",
               errno.ENFILE: "the system's open-file table is full: stop other programs or lower --jobs",
               errno.ENOMEM: "free memory, or lower --jobs"}


def environment_fault(err: OSError, where: str | Path) -> DataError | None:
    """``err`` as the run-level error naming its file (or ``where`` when the OS gave none, as
    pyarrow's writes do), when it is a fault of the machine; None otherwise."""
    if err.errno not in ENVIRONMENT:
        return None
    path = err.filename if err.filename is not None else "<stdout>" if err.errno == errno.EPIPE else where
    return DataError(path, f"{os.strerror(err.errno).lower()} ({errno.errorcode[err.errno]})", ENVIRONMENT[err.errno])


def output_fault(err: OSError, out: str | Path) -> OutputError:
    """``err``, met on the output folder ``out``, as the run-level error naming its file (``out``
    when the OS named none, as pyarrow's writes do)."""
    known = environment_fault(err, out)
    if known is not None:
        return OutputError(known.path, known.problem, known.fix)
    name = errno.errorcode.get(err.errno, "no errno")
    return OutputError(err.filename or out, f"cannot be used ({(err.strerror or str(err)).lower()}, {name})",
                       "check the disk --out is on, or pass another --out")
