"""Training-side torch readers of the shards: an ``IterableDataset`` (and a map-style twin) of query
frames, and ``collate``, which attaches the per-scan scene-graph tensors of
:func:`sgprep.train.index.load_graphs`.

Each item is one projected frame: its patch labels (and, for 3RScan, the labels against the
reference scan), optional patch features, the scan it shows, a temporal counterpart (another scan
of the same room) and ``candidates`` scans (the target plus scans of other rooms). Shards are
split across ranks and DataLoader workers **by file**, so each frame is yielded exactly once per
epoch whatever the worker count. torch is only needed here (``pip install sgprep[train]``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from sgprep.errors import DataError
from sgprep.train.candidates import negatives, stable_seed
from sgprep.train.index import ShardIndex

try:
    import torch
    from torch.utils.data import Dataset, IterableDataset, get_worker_info
except ImportError as err:
    raise ImportError("sgprep.train.data needs torch: pip install 'sgprep[train]'") from err


class _Frames:
    """Shared item logic of the two dataset flavours."""

    def __init__(self, out, dataset: str, split: str = "train", features: str | Path | None = None,
                 candidates: int = 10, seed: int = 0, rank: int = 0, world_size: int = 1):
        self.index = ShardIndex(out, dataset)
        self.scans = self.index.split_scans(split)
        if not self.scans:
            raise DataError(self.index.out / "manifest.json", f"split '{split}' has no projected scans",
                            "project that split or choose another")
        self.features = Path(features) if features else None
        self.candidates, self.seed = candidates, seed
        self.mine = self.scans[rank::world_size]  # shards are per scan: ranks get whole shards
        rooms: dict[str, list[str]] = {}
        for s in self.scans:
            rooms.setdefault(self.index.room_of[s], []).append(s)
        self.rooms = rooms

    def _read(self, scan_id: str) -> list[dict]:
        rows = pq.read_table(self.index.shard("patches", scan_id)).to_pylist()
        feats = {}
        if self.features is not None:
            path = self.features / f"part-{scan_id}.parquet"
            if not path.is_file():
                raise DataError(path, "is missing", "supply features for every scan: columns scan_id, frame_idx, "
                                "features (list<float32>, patches × dims)")
            feats = {r["frame_idx"]: r["features"] for r in pq.read_table(path).to_pylist()}
        return [self._item(scan_id, r, feats.get(r["frame_idx"])) for r in rows]

    def _item(self, scan_id: str, row: dict, feats) -> dict:
        room = self.index.room_of[scan_id]
        others = [s for s in self.rooms[room] if s != scan_id]
        pick = stable_seed(self.seed, scan_id, row["frame_idx"])
        item = {"scan_id": scan_id, "frame_idx": row["frame_idx"],
                "patch_labels": torch.tensor(row["labels"], dtype=torch.int64),
                "temporal_scan": others[pick % len(others)] if others else None,
                "candidates": [scan_id] + negatives(self.scans, self.index.room_of, room, self.candidates - 1, pick)}
        if "labels_reference" in row:
            item["labels_reference"] = torch.tensor(row["labels_reference"], dtype=torch.int64)
        if feats is not None:
            item["patch_features"] = torch.tensor(feats, dtype=torch.float32).reshape(len(row["labels"]), -1)
        return item


class FrameDataset(_Frames, IterableDataset):
    """Iterable dataset of query frames (module docstring); arguments as :class:`_Frames`. Each
    DataLoader worker reads a disjoint set of this rank's shards."""

    def __iter__(self):
        info = get_worker_info()
        scans = self.mine if info is None else self.mine[info.id::info.num_workers]
        for scan_id in scans:
            yield from self._read(scan_id)


class FrameMapDataset(_Frames, Dataset):
    """Map-style dataset of the same items (frames of this rank's shards, in scan order)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._rows = [(s, i) for s in self.mine
                      for i in range(pq.ParquetFile(self.index.shard("patches", s)).metadata.num_rows)]
        self._cache: tuple[str, list] | None = None

    def __len__(self):
        return len(self._rows)

    def __getitem__(self, k):
        scan_id, i = self._rows[k]
        if self._cache is None or self._cache[0] != scan_id:
            self._cache = (scan_id, self._read(scan_id))
        return self._cache[1][i]


def collate(items: list[dict], graphs: dict[str, dict] | None = None) -> dict:
    """Stack tensors, keep strings and scan lists as lists; with ``graphs`` (from :func:`load_graphs`),
    add ``graphs``: scan id → torch tensors of every scan the batch refers to (targets, temporal
    counterparts, candidates). Use ``functools.partial(collate, graphs=...)`` as ``collate_fn``."""
    out = {}
    for key in items[0]:
        values = [it[key] for it in items]
        out[key] = torch.stack(values) if hasattr(values[0], "shape") else values
    if graphs is not None:
        wanted = sorted({s for it in items for s in [it["scan_id"], it["temporal_scan"], *it["candidates"]]} - {None})
        out["graphs"] = {s: {k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in graphs[s].items()}
                         for s in wanted}
    return out
