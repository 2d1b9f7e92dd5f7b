"""Dataset readers: one accessor per scan (:class:`~sgprep.datasets.base.Scan`), the only way the
stages reach a dataset's files, and :func:`open_dataset`, the only place a dataset name picks one.
"""

from __future__ import annotations

from pathlib import Path

from sgprep.datasets.base import Dataset, Scan
from sgprep.datasets.rscan import RScan
from sgprep.datasets.scannet import ScanNet
from sgprep.errors import DataError

#: Dataset name → reader class.
READERS: dict[str, type] = {cls.name: cls for cls in (RScan, ScanNet)}


def open_dataset(name: str, root: str | Path) -> Dataset:
    """The reader of dataset ``name`` (``3rscan`` or ``scannet``) over ``root``."""
    if name not in READERS:
        raise DataError("--dataset", f"unknown dataset '{name}'", f"use one of {', '.join(READERS)}")
    return READERS[name](root)


__all__ = ["READERS", "Dataset", "RScan", "Scan", "ScanNet", "open_dataset"]
