"""``sgprep check``: validate a dataset before any long job, reporting every problem with its file.

One checker per dataset (:mod:`.rscan`, :mod:`.scannet`, :mod:`.scannetpp`); :func:`check_dataset` picks it by name.
The CLI exits non-zero unless the report is clean.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Callable

from sgprep.datasets import lookup
from sgprep.datasets.check.report import Finding, Report
from sgprep.datasets.check.rscan import check_rscan
from sgprep.datasets.check.scannet import check_scannet
from sgprep.datasets.check.scannetpp import check_scannetpp
from sgprep.datasets.scannetpp_dslr import ScanNetPPDslr

CHECKERS = {"3rscan": check_rscan, "scannet": check_scannet, "scannetpp": check_scannetpp,
            ScanNetPPDslr.name: partial(check_scannetpp, reader=ScanNetPPDslr)}


def check_dataset(name: str, root: str | Path, on_scan: Callable[[str], None] | None = None, quick: bool = False,
                  on_frame: Callable[[], None] | None = None) -> Report:
    """Check the ``name`` dataset under ``root`` (every frame decoded, or with ``quick`` the first and
    last of each scan); ``on_scan(scan_id)`` after each scan, ``on_frame()`` after each frame."""
    return lookup(CHECKERS, name)(root, on_scan, quick, on_frame)


__all__ = ["CHECKERS", "Finding", "Report", "check_dataset", "check_rscan", "check_scannet", "check_scannetpp"]
