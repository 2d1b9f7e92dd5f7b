"""Small text and JSON formats shared by the dataset readers, with errors that name the file."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from sgprep.errors import DataError
from sgprep.io.files import read_regular


def load_json(path: Path, key: str | None = None, kind: type = list):
    """A JSON file, or its top-level ``key`` (which must hold a ``kind``); DataError when the file
    is missing, not JSON, or not of that shape."""
    raw = read_regular(path, "re-download it")
    try:
        data = json.loads(raw)
    except json.JSONDecodeError as err:
        raise DataError(path, f"is not valid JSON ({err.msg} at line {err.lineno})", "re-download it") from None
    except ValueError as err:  # not UTF-8
        raise DataError(path, f"is not valid JSON ({err})", "re-download it") from None
    if key is None:
        return data
    if not isinstance(data, dict) or not isinstance(data.get(key), kind):
        raise DataError(path, f"has no '{key}' {kind.__name__}", "re-download it")
    return data[key]


def read_table(path: Path, columns: tuple[str, ...], fix: str, delimiter: str = ",") -> list[dict[str, str]]:
    """The rows of a CSV/TSV file with a header, as dicts; MissingFileError when absent, DataError
    when the header lacks one of ``columns`` or a row has another number of fields than the header
    (cut short or garbled); ``fix`` says what to do."""
    text = read_regular(path, fix).decode("utf-8", "replace")
    rows = list(csv.DictReader(text.splitlines(), delimiter=delimiter))
    if not rows or any(c not in rows[0] for c in columns):
        raise DataError(path, f"lacks the columns {', '.join(columns)}", fix)
    short = next((n for n, r in enumerate(rows, 2) if None in r or None in r.values()), None)
    if short is not None:
        raise DataError(path, f"row {short} does not have the header's columns (truncated?)", fix)
    return rows


def parse_key_values(path: Path, text: str) -> dict[str, str]:
    """``key = value`` lines (``_info.txt``, ScanNet ``scene*.txt``) → dict; no blank lines allowed."""
    out = {}
    for n, line in enumerate(text.splitlines(), 1):
        key, sep, value = line.partition(" = ")
        if not sep:
            raise DataError(path, f"line {n} is not 'key = value' ({line!r})",
                            "remove blank or malformed lines; 3DSSG's parsers split on ' = '")
        out[key.strip()] = value.strip()
    return out


def parse_matrix(path: Path, key: str, value: str, shape=(4, 4)) -> np.ndarray:
    try:
        return np.array(value.split(), dtype=np.float64).reshape(shape)
    except ValueError:
        raise DataError(path, f"'{key}' is not {np.prod(shape)} numbers") from None


def parse_pose(path: Path | str, text: str) -> np.ndarray:
    """4 rows of 4 numbers (camera-to-world, row-major) → (4, 4) float64; NaN/inf are kept."""
    try:
        return np.array(text.split(), dtype=np.float64).reshape(4, 4)
    except ValueError:
        raise DataError(path, "is not a 4×4 matrix of numbers", "re-export the frame's pose") from None
