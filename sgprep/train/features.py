"""The built-in patch descriptor: what each grid patch of a frame looks like, computed offline.

Per patch, the colour image (stored orientation) is reduced to a 4×4 grid of mean RGB cells plus
the patch's RGB standard deviation: 51 numbers in [0, 1]. It is no DINOv2, but it needs no model
download and carries what the synthetic scenes differ by (object colours and textures); real
features go in through ``FrameDataset(features=...)`` with the same layout.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from sgprep.config import Config
from sgprep.datasets import open_dataset
from sgprep.store.schemas import patch_feature_schema, view_feature_schema
from sgprep.store.shards import write_shard

CELLS = 4
DIMS = 3 * CELLS * CELLS + 3


def patch_descriptors(rgb: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """(rows·cols, DIMS) float32 descriptors of an (H, W, 3) uint8 image, patches row-major."""
    img = rgb.astype(np.float32) / 255.0
    cells = cv2.resize(img, (cols * CELLS, rows * CELLS), interpolation=cv2.INTER_AREA)
    cells = cells.reshape(rows, CELLS, cols, CELLS, 3).transpose(0, 2, 1, 3, 4).reshape(rows * cols, -1)
    small = cv2.resize(img, (cols * 8, rows * 8), interpolation=cv2.INTER_AREA)
    std = small.reshape(rows, 8, cols, 8, 3).std(axis=(1, 3)).reshape(rows * cols, 3)
    return np.concatenate([cells, std], 1).astype(np.float32)


def _projected_rgb(frame, cfg: Config) -> np.ndarray:
    """The frame's colour image at the resolution ``project`` labelled it at (stored orientation)."""
    rgb = frame.color()
    if cfg.project.resolution is not None:
        rgb = cv2.resize(rgb, tuple(cfg.project.resolution), interpolation=cv2.INTER_AREA)
    return rgb


def write_patch_features(cfg: Config, scan_ids: list[str]) -> Path:
    """``OUT/<dataset>/patch_features/part-<scan>.parquet`` for the frames ``project`` kept."""
    ds = open_dataset(cfg.dataset, cfg.root)
    rows, cols = cfg.project.patch_grid
    folder = Path(cfg.out) / cfg.dataset / "patch_features"
    for scan_id in scan_ids:
        kept = set(pq.read_table(Path(cfg.out) / cfg.dataset / "patches" / f"part-{scan_id}.parquet",
                                 columns=["frame_idx"]).column("frame_idx").to_pylist())
        frames, feats = [], []
        for frame in ds.scan(scan_id).frames():
            if frame.index in kept:
                frames.append(frame.index)
                feats.append(patch_descriptors(_projected_rgb(frame, cfg), rows, cols).reshape(-1))
        table = pa.table({"scan_id": [scan_id] * len(frames), "frame_idx": frames, "features": feats},
                         patch_feature_schema(rows * cols * DIMS))
        write_shard(table, folder / f"part-{scan_id}.parquet", {"descriptor": "sgprep builtin v1", "dims": DIMS})
    return folder


def view_descriptor(rgb: np.ndarray, crops) -> np.ndarray:
    """(3·CELLS², ) float32: the mean over crop levels of each crop's 4×4 grid of mean RGB."""
    img = rgb.astype(np.float32) / 255.0
    cells = []
    for x0, y0, x1, y1 in crops:
        crop = img[y0:max(y1, y0 + 1), x0:max(x1, x0 + 1)]
        cells.append(cv2.resize(crop, (CELLS, CELLS), interpolation=cv2.INTER_AREA).reshape(-1))
    return np.mean(cells, 0).astype(np.float32)


def write_view_features(cfg: Config, scan_ids: list[str]) -> Path:
    """``OUT/<dataset>/object_view_features/part-<scan>.parquet``: per object, the mean descriptor of
    its top-K views' multi-level crops (the image modality I; objects never seen get no row)."""
    ds = open_dataset(cfg.dataset, cfg.root)
    folder = Path(cfg.out) / cfg.dataset / "object_view_features"
    for scan_id in scan_ids:
        views = pq.read_table(Path(cfg.out) / cfg.dataset / "object_views" / f"part-{scan_id}.parquet").to_pylist()
        wanted: dict[int, list] = {}
        for row in views:
            for v in row["views"]:
                wanted.setdefault(v["frame_idx"], []).append((row["object_id"], v["crops"]))
        per_object: dict[int, list] = {}
        for frame in ds.scan(scan_id).frames():
            if frame.index not in wanted:
                continue
            rgb = _projected_rgb(frame, cfg)
            for oid, crops in wanted[frame.index]:
                per_object.setdefault(oid, []).append(view_descriptor(rgb, crops))
        ids = sorted(per_object)
        table = pa.table({"scan_id": [scan_id] * len(ids), "object_id": ids,
                          "features": [np.mean(per_object[i], 0) for i in ids]}, view_feature_schema(3 * CELLS * CELLS))
        write_shard(table, folder / f"part-{scan_id}.parquet", {"descriptor": "sgprep builtin view v1"})
    return folder
