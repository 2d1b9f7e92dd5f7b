"""The one exception type for bad input data.

Every reader raises :class:`DataError` with the offending file, what is wrong with it and what
the user can do, so the CLI can print a single line instead of a traceback.
"""

from __future__ import annotations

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


class MissingFileError(DataError):
    """A file the layout requires is absent (a kind of :class:`DataError`, so readers and checks can
    tell "missing" from "unreadable")."""

    def __init__(self, path: str | Path, fix: str = ""):
        super().__init__(path, "is missing", fix)
