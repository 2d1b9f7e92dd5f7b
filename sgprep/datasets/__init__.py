"""Dataset readers: one accessor per scan (:class:`~sgprep.datasets.base.Scan`), the only way the
stages reach a dataset's files; :func:`reader`, the only place a dataset name picks one; and
:func:`select_scans`, the scans a run works on.
"""

from __future__ import annotations

from pathlib import Path

from sgprep.config import Config
from sgprep.datasets.base import Dataset, Scan
from sgprep.datasets.rscan import RScan
from sgprep.datasets.scannet import ScanNet
from sgprep.datasets.scannetpp import ScanNetPP
from sgprep.datasets.scannetpp_dslr import ScanNetPPDslr
from sgprep.errors import DataError

#: Dataset name → reader class.
READERS: dict[str, type] = {cls.name: cls for cls in (RScan, ScanNet, ScanNetPP, ScanNetPPDslr)}


def lookup(table: dict, name: str):
    """``table[name]`` for a dataset name, or a DataError listing the known ones."""
    if name not in table:
        raise DataError("--dataset", f"unknown dataset '{name}'", f"use one of {', '.join(table)}")
    return table[name]


def reader(name: str) -> type:
    """The reader class of dataset ``name`` (``3rscan``, ``scannet``, ``scannetpp``, ``scannetpp-dslr``):
    its layout facts (``sideways``, ``has_reference``) without opening a root."""
    return lookup(READERS, name)


#: Readers opened in this process, by (name, root, size and mtime of each dataset-level file): a
#: stage and its per-scan jobs parse 3RScan.json / objects.json once, not once per scan, and a
#: changed file opens the dataset afresh.
_OPENED: dict[tuple, Dataset] = {}


def open_dataset(name: str, root: str | Path) -> Dataset:
    """The reader of dataset ``name`` over ``root`` (one per process while its files are unchanged)."""
    cls, root = reader(name), Path(root)
    stamps = tuple((p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in cls.shared_files(root)) \
        if root.is_dir() else ()
    key = (name, str(root), str(root.resolve()), stamps)  # a reader keeps its root as given: both
    if key not in _OPENED:
        if len(_OPENED) > 8:
            _OPENED.clear()
        _OPENED[key] = cls(root)
    return _OPENED[key]


def select_scans(cfg: Config) -> tuple[dict[str, list[str]], list[str]]:
    """(the dataset's splits under ``cfg.split_scheme``, the scans of ``cfg.split`` in dataset order;
    ``all`` selects every scan). The dataset-level files are validated first: a broken root is a
    run-level DataError."""
    dataset = open_dataset(cfg.dataset, cfg.root)
    dataset.validate()
    splits = dataset.splits(cfg.split_scheme)
    every = dataset.scan_ids()
    wanted = set(every) if cfg.split == "all" else set(splits[cfg.split])
    return splits, [s for s in every if s in wanted]


__all__ = ["READERS", "Dataset", "RScan", "Scan", "ScanNet", "ScanNetPP", "ScanNetPPDslr", "lookup", "open_dataset",
           "reader", "select_scans"]
