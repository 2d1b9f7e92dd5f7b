"""``sgprep features``: frozen DINOv2 features of every projected scan, as two tables.

* ``patch_tokens``: per frame of the ``patches`` table, the chosen block's facet of every patch
  (CLS dropped, L2-normalised), ``rows × cols × dims`` flattened in ``patches.labels`` order.
* ``object_embeddings``: per object of ``object_views``, per top-K view, the mean over its crop
  levels of the CLS token (L2-normalised per level, the mean not re-normalised, as the original).

:func:`feature_scan` is the unit of work (frames decoded ahead in threads, the model batched);
:func:`run` runs it over a dataset through the shared stage driver. docs/features.md has the rest.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pyarrow as pa

from sgprep import __version__
from sgprep.config import Config, FeaturesConfig
from sgprep.datasets import open_dataset, select_scans
from sgprep.errors import DataError
from sgprep.features.backbone import (BACKBONES, Spec, default_block, find_weights, load_backbone,
                                      resolve_device)
from sgprep.features.images import crop_inputs, frame_input, to_patch_order, token_grid
from sgprep.store.layout import read_scan
from sgprep.store.manifest import Manifest, settings_hash
from sgprep.store.output import locked
from sgprep.store.runner import ordered_map, scan_errors
from sgprep.store.schemas import DINOV2_TABLES, feature_schemas
from sgprep.store.shards import sha256, write_shard
from sgprep.store.stage import Stage, run_stage

DECODERS = 2  # threads decoding and resizing frames ahead of the model


@dataclass(frozen=True)
class FeatureJob:
    """Everything :func:`feature_scan` needs; plain data, so it pickles to any worker."""

    cfg: Config
    scan_id: str
    spec: Spec


def feature_scan(job: FeatureJob, threads: int = 1) -> dict:
    """Compute and write one scan's two tables; returns its manifest entry. Bad data is reported, not raised."""
    report = {"frames": 0, "objects": 0, "views": 0, "error": None}
    with scan_errors(job.scan_id, report, job.cfg.out) as failed:
        tables = scan_tables(job, threads)
        folder, meta = Path(job.cfg.out) / job.cfg.dataset, table_metadata(job)
        shards = {}
        for name, table in tables.items():
            path = folder / name / f"part-{job.scan_id}.parquet"
            shards[name] = {"path": str(path.relative_to(Path(job.cfg.out))), **write_shard(table, path, meta)}
        report.update(frames=tables["patch_tokens"].num_rows, objects=tables["object_embeddings"].num_rows,
                      views=sum(len(v) for v in tables["object_embeddings"].column("frame_idx").to_pylist()))
        return {"scan_id": job.scan_id, "shards": shards, "report": report}
    return failed


def table_metadata(job: FeatureJob) -> dict:
    f = job.cfg.features
    rows, cols = token_grid(f.resize)
    return {"sgprep_version": __version__, "backbone": f.backbone, "block": job.spec.block, "facet": f.facet,
            "rows": rows, "cols": cols, "dims": BACKBONES[f.backbone][0], "dtype": f.dtype,
            "weights_sha256": job.spec.sha256}


def scan_tables(job: FeatureJob, threads: int) -> dict[str, pa.Table]:
    """The ``patch_tokens`` and ``object_embeddings`` tables of one scan."""
    cfg, f = job.cfg, job.cfg.features
    scan = open_dataset(cfg.dataset, cfg.root).scan(job.scan_id)
    kept = set(_read(cfg, "patches", job.scan_id, ["frame_idx"]).column("frame_idx").to_pylist())
    views = _read(cfg, "object_views", job.scan_id).to_pylist()
    wanted: dict[int, list] = {}  # frame → [(object, rank, crops)]
    for row in views:
        for rank, v in enumerate(row["views"]):
            wanted.setdefault(v["frame_idx"], []).append((row["object_id"], rank, v["crops"]))
    _threads(threads)
    model = load_backbone(job.spec)
    frames = [fr for fr in scan.frames() if fr.index in kept or fr.index in wanted]
    res = cfg.project.resolution
    tokens, cls = _encode(model, f, ordered_map(lambda fr: _prepare(fr, f, fr.index in kept, wanted, res),
                                                frames, DECODERS))
    rows, cols = token_grid(f.resize)
    if set(tokens) != kept:
        raise DataError(f"{cfg.dataset}/patches/part-{job.scan_id}.parquet", f"lists frames "
                        f"{sorted(kept - set(tokens))[:3]} that the scan no longer has",
                        f"rerun `sgprep project --dataset {cfg.dataset}`")
    schemas = feature_schemas(rows * cols + (0 if f.drop_cls else 1), BACKBONES[f.backbone][0],
                              cfg.project.crop_levels, f.dtype, f.keep_levels)
    return {"patch_tokens": _token_table(job.scan_id, tokens, schemas["patch_tokens"]),
            "object_embeddings": _object_table(job.scan_id, views, cls, f, schemas["object_embeddings"])}


def _threads(threads: int) -> None:
    """Let torch use this task's share of the cores (the runner caps BLAS pools to 1 around tasks)."""
    import torch
    from threadpoolctl import threadpool_limits

    threadpool_limits(threads)
    torch.set_num_threads(max(1, threads))


def _prepare(frame, f: FeaturesConfig, tokens: bool, wanted: dict, resolution) -> tuple:
    """(frame index, token input or None, turned, [(object, rank, (L, 3, S, S) crops)]), decoded
    ahead. Crop boxes are at ``project``'s ``resolution`` (None: the colour's), scaled to the colour."""
    rgb = frame.color()
    turn = frame.sideways and f.upright
    h, w = rgb.shape[:2]
    scale = (1.0, 1.0) if resolution is None else (w / resolution[0], h / resolution[1])
    image = frame_input(rgb, f.resize, turn, f.mean, f.std) if tokens else None
    crops = [(oid, rank, crop_inputs(rgb, boxes, scale, turn, f.crop_size, f.mean, f.std))
             for oid, rank, boxes in wanted.get(frame.index, [])]
    return frame.index, image, turn, crops


def _encode(model, f: FeaturesConfig, prepared) -> tuple[dict, dict]:
    """Run the model over prepared frames in batches of ``batch_size``: frame → (P, D) patch tokens
    in ``patches`` order, (object, rank) → (L, D) CLS tokens of the view's levels."""
    rows, cols = token_grid(f.resize)
    dtype = np.dtype(f.dtype)
    tokens, cls = {}, {}
    frame_batch, crop_batch = [], []

    def flush_frames():
        out = model(np.stack([x for _, x, _ in frame_batch]), f.l2_norm)
        for (index, _, turned), t in zip(frame_batch, out):
            grid = to_patch_order(t[1:], rows, cols, turned)
            tokens[index] = (grid if f.drop_cls else np.concatenate([t[:1], grid])).astype(dtype)
        frame_batch.clear()

    def flush_crops():
        out = model(np.concatenate([x for _, x in crop_batch]), f.l2_norm)[:, 0]
        at = 0
        for key, x in crop_batch:
            cls[key] = out[at:at + len(x)]
            at += len(x)
        crop_batch.clear()

    for index, image, turned, crops in prepared:
        if image is not None:
            frame_batch.append((index, image, turned))
        crop_batch.extend(((oid, rank), x) for oid, rank, x in crops)
        if len(frame_batch) >= f.batch_size:
            flush_frames()
        if sum(len(x) for _, x in crop_batch) >= f.batch_size:
            flush_crops()
    if frame_batch:
        flush_frames()
    if crop_batch:
        flush_crops()
    return tokens, cls


def _token_table(scan_id: str, tokens: dict, schema: pa.Schema) -> pa.Table:
    frames = sorted(tokens)
    size = schema.field("tokens").type.list_size
    flat = np.concatenate([tokens[i].reshape(-1) for i in frames]) if frames else np.zeros(0, np.float16)
    values = pa.FixedSizeListArray.from_arrays(pa.array(flat), size)
    return pa.table({"scan_id": pa.array([scan_id] * len(frames), pa.string()),
                     "frame_idx": pa.array(frames, pa.int32()), "tokens": values}, schema)


def _object_table(scan_id: str, views: list[dict], cls: dict, f: FeaturesConfig, schema: pa.Schema) -> pa.Table:
    dtype = np.dtype(f.dtype)
    cols = {"scan_id": [], "object_id": [], "frame_idx": [], "embeddings": []}
    if f.keep_levels:
        cols["levels"] = []
    for row in views:
        per = [cls[(row["object_id"], rank)] for rank in range(len(row["views"]))]
        cols["scan_id"].append(scan_id)
        cols["object_id"].append(row["object_id"])
        cols["frame_idx"].append([v["frame_idx"] for v in row["views"]])
        cols["embeddings"].append([p.mean(0).astype(dtype) for p in per])  # no re-normalisation, as the original
        if f.keep_levels:
            cols["levels"].append([p.reshape(-1).astype(dtype) for p in per])
    return pa.table(cols, schema)


def _read(cfg: Config, table: str, scan_id: str, columns=None) -> pa.Table:
    rows = read_scan(cfg.out, cfg.dataset, table, scan_id, columns)
    if rows is None:
        raise DataError(Path(cfg.out) / cfg.dataset / table / f"part-{scan_id}.parquet", "is missing",
                        f"rerun `sgprep project --dataset {cfg.dataset}`")
    return rows


def spec_of(cfg: Config) -> Spec:
    """The backbone a run uses: weights found (never fetched), block and device resolved."""
    f = cfg.features
    rows, cols = token_grid(f.resize)
    if (rows, cols) != tuple(cfg.project.patch_grid):
        raise DataError("features.resize", f"{f.resize[0]}×{f.resize[1]} gives a {rows}×{cols} token grid, but "
                        f"project.patch_grid is {cfg.project.patch_grid[0]}×{cfg.project.patch_grid[1]}",
                        "make them agree: 14 px patches over the same grid (docs/features.md)")
    weights = find_weights(f.backbone, f.weights)
    if not weights.is_file():
        raise DataError(weights, "is missing", "pass --weights an existing checkpoint (docs/features.md)")
    local = cfg.executor == "local"  # a cluster's driver may have no GPU: its workers resolve the device
    return Spec(f.backbone, str(weights.resolve()), sha256(weights), default_block(f.backbone, f.block),
                f.facet, resolve_device(f.device) if local else f.device)


def run(cfg: Config, on_scan=None, force: bool = False, on_note=None) -> tuple[Path, list[dict]]:
    """The features of every selected scan ``project`` wrote, resuming: a scan is recomputed when its
    frames or its ``patches``/``object_views`` shards changed; other settings or weights are refused
    (or replaced with ``--force``)."""
    spec = spec_of(cfg)
    # a bad weights file fails here, once, before any scan (checked on the CPU where workers are elsewhere)
    load_backbone(spec if cfg.executor == "local" else replace(spec, device="cpu"))
    with locked(cfg.out):
        splits, scans = select_scans(cfg)
        projected = Manifest(cfg.out, cfg.dataset, "project").section.get("scans", {})
        scans = [s for s in scans if s in projected and not projected[s]["report"]["error"]]
        f = cfg.features.model_dump(mode="json", exclude={"weights", "device", "batch_size"})
        settings = settings_hash({"features": f, "block": spec.block, "weights": spec.sha256,
                                  "project": cfg.project.model_dump(mode="json")})
        stage = Stage("dinov2", DINOV2_TABLES, settings, feature_scan, lambda s: FeatureJob(cfg, s, spec),
                      inputs=lambda s: " ".join(projected[s]["shards"][t]["sha256"] for t in ("patches", "object_views")),
                      extra={"backbone": spec.backbone, "block": spec.block, "weights": spec.weights},
                      gpus=1.0 if cfg.features.device == "cuda" else 0.0)
        return run_stage(cfg, stage, splits, scans, on_scan, force, on_note)
