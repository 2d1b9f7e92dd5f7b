"""Generated datasets kept in the user cache: the synthetic training set ``sgprep train-minimal``
uses when no dataset is given, and the bundled sample wherever ``sample_data/`` is not at hand.

The bundled sample (2 rooms) cannot show learning: one training room, and no held-out scene of
another room to rank against. So a first run without ``--root`` generates 12 rooms × (1 + 2
rescans) × 6 frames once, 8 of the rooms marked validation (resplit: 3 val rooms, 5 test rooms,
so test queries rank among N = 10 scenes), and keeps it in the user cache for later runs. A
dataset without rescans (ScanNet++) gets the same rooms of one scan each (:func:`training_set`).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Callable

from sgprep import cache_root
from sgprep.config import SampleConfig
from sgprep.datasets import reader
from sgprep.io.files import write_text_atomic

#: The generated set: enough rooms for N = 10 in the test split, small enough for ~1 min on 2 cores.
TRAINING_SET = SampleConfig(rooms=12, rescans=2, frames=6, seed=3, detail=2.0, validation=8)
_DONE = "sgprep-sample.json"  # written last: a folder without it is an interrupted generation


def training_set(dataset: str) -> SampleConfig:
    """:data:`TRAINING_SET` as ``dataset``'s sample writer can make it: without rescans where the
    dataset has none (its reader's ``has_rescans``)."""
    return TRAINING_SET if reader(dataset).has_rescans else TRAINING_SET.model_copy(update={"rescans": 0})


def cached_path(dataset: str, cfg: SampleConfig = TRAINING_SET, kind: str = "train-minimal") -> Path:
    """Where the generated set of these parameters lives (a hash of them names it)."""
    key = hashlib.sha256(json.dumps([dataset, cfg.model_dump()], sort_keys=True).encode()).hexdigest()[:12]
    return cache_root() / f"{kind}-{dataset}-{key}"


def ready(path: Path) -> bool:
    """Whether ``path`` holds a completely generated set."""
    return (path / _DONE).is_file()


def cached(dataset: str, write: Callable[[Path], object], cfg: SampleConfig = TRAINING_SET,
           kind: str = "train-minimal") -> tuple[Path, bool]:
    """The generated set's root and whether this call generated it. ``write(folder)`` writes the
    dataset; it runs in a temporary folder renamed into place when complete, so an interrupted or
    concurrent first run never leaves a half-written set behind."""
    final = cached_path(dataset, cfg, kind)
    if ready(final):
        return final, False
    final.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=final.name + ".", dir=final.parent))
    try:
        write(work)
        write_text_atomic(work / _DONE, json.dumps({"dataset": dataset, **cfg.model_dump()}, indent=1) + "\n")
        if final.exists():  # an older interrupted attempt (no marker), or another run won the race
            if ready(final):
                return final, False
            shutil.rmtree(final)
        os.replace(work, final)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return final, True
