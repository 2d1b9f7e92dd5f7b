"""The built-in patch descriptor: what each grid patch of a frame looks like, computed offline.

Per patch, the colour image (stored orientation) is reduced to a 4×4 grid of mean RGB cells plus
the patch's RGB standard deviation: 51 numbers in [0, 1]. It is no DINOv2, but it needs no model
download and carries what the synthetic scenes differ by (object colours and textures); real
features go in through ``FrameDataset(features=...)`` with the same layout.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa

from sgprep.config import Config
from sgprep.datasets import open_dataset, select_scans
from sgprep.errors import DataError
from sgprep.store.layout import read_scan
from sgprep.store.manifest import Manifest, config_hash, settings_hash
from sgprep.store.output import locked
from sgprep.store.runner import scan_errors
from sgprep.store.schemas import patch_feature_schema, view_feature_schema
from sgprep.store.shards import write_shard
from sgprep.store.stage import Stage, run_stage

CELLS = 4
DIMS = 3 * CELLS * CELLS + 3
PATCH_DESCRIPTOR, VIEW_DESCRIPTOR = "sgprep builtin v1", "sgprep builtin view v1"
FEATURE_TABLES = ("patch_features", "object_view_features")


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


def patch_table(cfg: Config, scan, kept: set[int]) -> pa.Table:
    """``patch_features`` of one scan: the descriptors of the frames ``project`` kept."""
    rows, cols = cfg.project.patch_grid
    frames, feats = [], []
    for frame in scan.frames():
        if frame.index in kept:
            frames.append(frame.index)
            feats.append(patch_descriptors(_projected_rgb(frame, cfg), rows, cols).reshape(-1))
    return pa.table({"scan_id": [scan.scan_id] * len(frames), "frame_idx": frames, "features": feats},
                    patch_feature_schema(rows * cols * DIMS))


def view_descriptor(rgb: np.ndarray, crops) -> np.ndarray:
    """(3·CELLS², ) float32: the mean over crop levels of each crop's 4×4 grid of mean RGB."""
    img = rgb.astype(np.float32) / 255.0
    cells = []
    for x0, y0, x1, y1 in crops:
        crop = img[y0:max(y1, y0 + 1), x0:max(x1, x0 + 1)]
        cells.append(cv2.resize(crop, (CELLS, CELLS), interpolation=cv2.INTER_AREA).reshape(-1))
    return np.mean(cells, 0).astype(np.float32)


def view_table(cfg: Config, scan, views: list[dict]) -> pa.Table:
    """``object_view_features`` of one scan: per object, the mean descriptor of its top-K views'
    multi-level crops (the image modality I; objects never seen get no row)."""
    wanted: dict[int, list] = {}
    for row in views:
        for v in row["views"]:
            wanted.setdefault(v["frame_idx"], []).append((row["object_id"], v["crops"]))
    per_object: dict[int, list] = {}
    for frame in scan.frames():
        if frame.index not in wanted:
            continue
        rgb = _projected_rgb(frame, cfg)
        for oid, crops in wanted[frame.index]:
            per_object.setdefault(oid, []).append(view_descriptor(rgb, crops))
    ids = sorted(per_object)
    return pa.table({"scan_id": [scan.scan_id] * len(ids), "object_id": ids,
                     "features": [np.mean(per_object[i], 0) for i in ids]}, view_feature_schema(3 * CELLS * CELLS))


@dataclass(frozen=True)
class FeatureJob:
    """Everything :func:`feature_scan` needs; plain data, so it pickles to any worker."""

    cfg: Config
    scan_id: str


def feature_scan(job: FeatureJob, threads: int = 1) -> dict:
    """Write one scan's ``patch_features`` and ``object_view_features``; returns its manifest entry."""
    cfg, scan_id = job.cfg, job.scan_id
    report = {"frames": 0, "objects": 0, "error": None}
    with scan_errors(scan_id, report, cfg.out) as failed:
        scan = open_dataset(cfg.dataset, cfg.root).scan(scan_id)
        folder = Path(cfg.out) / cfg.dataset
        kept = set(_read(cfg, "patches", scan_id, ["frame_idx"]).column("frame_idx").to_pylist())
        views = _read(cfg, "object_views", scan_id).to_pylist()
        tables = {"patch_features": (patch_table(cfg, scan, kept), {"descriptor": PATCH_DESCRIPTOR, "dims": DIMS}),
                  "object_view_features": (view_table(cfg, scan, views), {"descriptor": VIEW_DESCRIPTOR})}
        shards = {}
        for name, (table, meta) in tables.items():
            path = folder / name / f"part-{scan_id}.parquet"
            shards[name] = {"path": str(path.relative_to(Path(cfg.out))), **write_shard(table, path, meta)}
        report["frames"], report["objects"] = tables["patch_features"][0].num_rows, \
            tables["object_view_features"][0].num_rows
        return {"scan_id": scan_id, "shards": shards, "report": report}
    return failed


def _read(cfg: Config, table: str, scan_id: str, columns=None):
    """A projected scan's rows of ``table``, per-scan or packed."""
    rows = read_scan(cfg.out, cfg.dataset, table, scan_id, columns)
    if rows is None:
        raise DataError(Path(cfg.out) / cfg.dataset / table / f"part-{scan_id}.parquet", "is missing",
                        f"rerun `sgprep project --dataset {cfg.dataset}`")
    return rows


def run(cfg: Config, on_scan=None, force: bool = False, on_note=None) -> tuple[Path, list[dict]]:
    """The built-in features of every selected scan that ``project`` wrote, resuming: a scan is
    recomputed when its frames or its ``patches``/``object_views`` shards changed."""
    with locked(cfg.out):
        splits, scans = select_scans(cfg)
        projected = Manifest(cfg.out, cfg.dataset, "project").section.get("scans", {})
        scans = [s for s in scans if s in projected and not projected[s]["report"]["error"]]
        settings = settings_hash({"project": config_hash(cfg), "patch": PATCH_DESCRIPTOR, "view": VIEW_DESCRIPTOR})
        stage = Stage("features", FEATURE_TABLES, settings, feature_scan, lambda s: FeatureJob(cfg, s),
                      inputs=lambda s: " ".join(projected[s]["shards"][t]["sha256"] for t in ("patches", "object_views")))
        return run_stage(cfg, stage, splits, scans, on_scan, force, on_note)
