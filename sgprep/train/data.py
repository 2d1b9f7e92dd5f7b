"""Training-side torch readers of the shards: a streaming ``IterableDataset`` of query frames, a
map-style twin, and ``collate``, which attaches the per-scan scene-graph tensors of
:func:`sgprep.train.index.load_graphs`.

Each item is one projected frame: its patch labels (and, for 3RScan, the labels against the
reference scan), optional patch features, the scan it shows, a temporal counterpart (another scan
of the same room) and ``candidates`` scans: the target, then scans of other rooms of the same split
(the N negative graphs), drawn with the seed and the epoch.

**Balance.** :class:`FrameDataset` gives every rank, and every DataLoader worker of a rank, the
same number of items per epoch, whatever the frame counts of the scans: the epoch's frame list is
cut into equal contiguous runs, and the last runs are **padded** by wrapping around to the first
frames (as torch's ``DistributedSampler`` does), or, with ``drop_last=True``, the tail is dropped.
So no rank is ever empty, and DDP never waits on a rank that has run out.

**Shuffling.** With ``shuffle=True`` each epoch (:meth:`FrameDataset.set_epoch`) permutes the
shards, then streams every consumer's run through a bounded shuffle buffer (``buffer`` items), so
a batch mixes frames of many scans while each shard is still read once, front to back.

torch is only needed here (``pip install sgprep[train]``).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from pathlib import Path

import numpy as np

from sgprep.errors import DataError
from sgprep.store.layout import read_folder_scan
from sgprep.train.candidates import negatives, stable_seed
from sgprep.train.index import ShardIndex

try:
    import torch
    from torch.utils.data import Dataset, IterableDataset, get_worker_info
except ImportError as err:
    raise ImportError("sgprep.train.data needs torch: pip install 'sgprep[train]'") from err


class _Frames:
    """What both flavours share: the split's scans and rooms, shard reading and item building.

    Args:
        out, dataset: the output root and dataset the shards were written for.
        split: ``train``, ``val``, ``test`` or ``all``.
        features: folder of ``part-<scan>.parquet`` with ``scan_id``, ``frame_idx``, ``features``
            (list<float32>, patches × dims row-major), e.g. ``OUT/<dataset>/patch_features``, or
            ``sgprep features``' ``OUT/<dataset>/patch_tokens`` (``tokens``, float16 or float32).
        candidates: scans per item: the target plus ``candidates - 1`` of other rooms.
        seed: seeds the negatives, temporal picks and shuffling.
    """

    def __init__(self, out, dataset: str, split: str = "train", features: str | Path | None = None,
                 candidates: int = 10, seed: int = 0):
        self.index = ShardIndex(out, dataset)
        self.scans = self.index.split_scans(split)
        if not self.scans:
            raise DataError(self.index.out / "manifest.json", f"split '{split}' has no projected scans",
                            "project that split or choose another")
        self.features = Path(features) if features else None
        self.candidates, self.seed, self.epoch = candidates, seed, 0
        self.frames = {s: self.index.rows("patches", s) for s in self.scans}
        self.rooms: dict[str, list[str]] = {}
        for s in self.scans:
            self.rooms.setdefault(self.index.room_of[s], []).append(s)

    def set_epoch(self, epoch: int) -> None:
        """Draw this epoch's negatives (and, for :class:`FrameDataset`, its order) from ``epoch``."""
        self.epoch = epoch

    def feature_dims(self) -> int:
        """D of the patch features (read from the first scan's shard)."""
        if self.features is None:
            raise ValueError("this dataset was made without features")
        return self._shard(self.scans[0])["features"].shape[2]

    def _shard(self, scan_id: str) -> dict[str, np.ndarray]:
        """A scan's frames as arrays: ``frame_idx`` (F,), ``labels`` (F, P) and, where present,
        ``labels_reference`` (F, P) and ``features`` (F, P, D) float32."""
        table = self.index.read("patches", scan_id)
        arrays = {"frame_idx": table.column("frame_idx").to_numpy()}
        for name in ("labels", "labels_reference"):
            if name in table.column_names:
                arrays[name] = _rows(table.column(name), table.num_rows).astype(np.int64)
        if self.features is not None:
            arrays["features"] = self._features(scan_id, arrays["frame_idx"], arrays["labels"].shape[1])
        return arrays

    def _features(self, scan_id: str, frame_idx: np.ndarray, cells: int) -> np.ndarray:
        path = self.features / f"part-{scan_id}.parquet"
        table = read_folder_scan(self.features, scan_id)  # per-scan or packed
        if table is None:
            raise DataError(path, "is missing", "supply features for every scan: columns scan_id, frame_idx, "
                            "features (list<float32>, patches × dims)")
        row_of = {int(f): k for k, f in enumerate(table.column("frame_idx").to_numpy())}
        missing = [int(f) for f in frame_idx if int(f) not in row_of]
        if missing:
            raise DataError(path, f"has no features for frame(s) {missing[:3]}", "supply every projected frame")
        column = "tokens" if "tokens" in table.column_names else "features"  # `sgprep features`' patch_tokens
        flat = _rows(table.column(column), table.num_rows).astype(np.float32)
        return flat[[row_of[int(f)] for f in frame_idx]].reshape(len(frame_idx), cells, -1)

    def _item(self, scan_id: str, shard: dict[str, np.ndarray], i: int) -> dict:
        room = self.index.room_of[scan_id]
        others = [s for s in self.rooms[room] if s != scan_id]
        frame = int(shard["frame_idx"][i])
        pick = stable_seed(self.seed, self.epoch, scan_id, frame)
        # copies, so a consumer that edits an item in place cannot alter the cached shard
        item = {"scan_id": scan_id, "frame_idx": frame, "patch_labels": torch.tensor(shard["labels"][i]),
                "temporal_scan": others[pick % len(others)] if others else None,
                "candidates": [scan_id] + negatives(self.scans, self.index.room_of, room, self.candidates - 1, pick)}
        if "labels_reference" in shard:
            item["labels_reference"] = torch.tensor(shard["labels_reference"][i])
        if "features" in shard:
            item["patch_features"] = torch.tensor(shard["features"][i])
        return item


def _rows(column, rows: int) -> np.ndarray:
    """A list column of equal-length rows as a (rows, length) array."""
    values = column.combine_chunks().flatten().to_numpy(zero_copy_only=False)
    return values.reshape(rows, -1)


class FrameDataset(_Frames, IterableDataset):
    """Streaming dataset of query frames, balanced over ranks and workers (module docstring).

    Args (besides :class:`_Frames`'s):
        shuffle: permute shards every epoch and mix frames through a ``buffer``-item buffer.
        buffer: shuffle-buffer size in items (memory: ``buffer`` × one frame's features).
        drop_last: drop the tail that does not split evenly instead of padding it.
        rank, world_size: this process's place among the distributed ranks.
    """

    def __init__(self, *args, shuffle: bool = False, buffer: int = 256, drop_last: bool = False,
                 rank: int = 0, world_size: int = 1, **kwargs):
        super().__init__(*args, **kwargs)
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is not in [0, {world_size})")
        self.shuffle, self.buffer, self.drop_last = shuffle, max(1, buffer), drop_last
        self.rank, self.world_size = rank, world_size

    def __len__(self) -> int:
        """Items this rank yields per epoch with one worker (W workers: W · ``ceil(len / W)`` if padding)."""
        return _share(sum(self.frames.values()), self.world_size, self.drop_last)

    def run(self, worker: int = 0, workers: int = 1) -> list[tuple[str, int]]:
        """This epoch's (scan, row) pairs for one worker of this rank, in reading order."""
        order = list(self.scans)
        if self.shuffle:
            np.random.default_rng(stable_seed(self.seed, "shuffle", self.epoch)).shuffle(order)
        pairs = [(s, i) for s in order for i in range(self.frames[s])]
        mine = _cut(pairs, self.rank, self.world_size, self.drop_last)
        return _cut(mine, worker, workers, self.drop_last)

    def __iter__(self):
        info = get_worker_info()
        pairs = self.run(*(0, 1) if info is None else (info.id, info.num_workers))
        items = self._stream(pairs)
        if not self.shuffle:
            yield from items
            return
        rng = np.random.default_rng(stable_seed(self.seed, "buffer", self.epoch, self.rank, info.id if info else 0))
        pool: list[dict] = []
        for item in items:
            if len(pool) < self.buffer:
                pool.append(item)
                continue
            k = int(rng.integers(len(pool)))
            yield pool[k]
            pool[k] = item
        for k in rng.permutation(len(pool)):
            yield pool[k]

    def _stream(self, pairs: list[tuple[str, int]]):
        """Items of ``pairs``, reading each run of one scan's rows from its shard once."""
        current, shard = None, None
        for scan_id, i in pairs:
            if scan_id != current:
                current, shard = scan_id, self._shard(scan_id)
            yield self._item(scan_id, shard, i)


def _share(total: int, parts: int, drop_last: bool) -> int:
    """Items per part: ``ceil`` when padding, ``floor`` when dropping."""
    return total // parts if drop_last else math.ceil(total / parts)


def _cut(items: list, part: int, parts: int, drop_last: bool) -> list:
    """The ``part``-th of ``parts`` equal contiguous runs of ``items``, padded by wrapping around."""
    size = _share(len(items), parts, drop_last)
    if not items:
        return []
    wrapped = items * math.ceil(size * parts / len(items)) if size * parts > len(items) else items
    return wrapped[part * size:(part + 1) * size]


class FrameMapDataset(_Frames, Dataset):
    """Map-style dataset of the same items: every frame of the split, scan by scan. Use torch's
    ``DistributedSampler`` to split it over ranks.

    Decoded shards are kept in a least-recently-used cache of ``cache_mb`` megabytes, so random
    access costs what sequential access does while the split fits (benchmarks/loaders.py); past
    that, a miss reads one shard. For data far beyond memory, stream with :class:`FrameDataset`.
    """

    def __init__(self, *args, cache_mb: float = 2048, **kwargs):
        super().__init__(*args, **kwargs)
        self._pairs = [(s, i) for s in self.scans for i in range(self.frames[s])]
        self._cache: OrderedDict[str, dict] = OrderedDict()
        self._budget, self._bytes = cache_mb * 1e6, 0

    def __len__(self):
        return len(self._pairs)

    def __getitem__(self, k):
        scan_id, i = self._pairs[k]
        shard = self._cache.get(scan_id)
        if shard is None:
            shard = self._cache[scan_id] = self._shard(scan_id)
            self._bytes += sum(a.nbytes for a in shard.values())
            while self._bytes > self._budget and len(self._cache) > 1:
                _, old = self._cache.popitem(last=False)
                self._bytes -= sum(a.nbytes for a in old.values())
        self._cache.move_to_end(scan_id)
        return self._item(scan_id, shard, i)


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
