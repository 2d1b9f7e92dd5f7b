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
from sgprep.errors import DataError, install_hint
from sgprep.features import precision
from sgprep.features.backbone import (Spec, check_weights, default_block, load_backbone, release_backbones,
                                      resolve_device)
from sgprep.features.checkpoint import BACKBONES, file_problem, find_weights
from sgprep.features.images import crop_pixels, frame_pixels, to_patch_order, token_grid
from sgprep.store.layout import read_scan
from sgprep.store.manifest import Manifest, settings_hash
from sgprep.store.output import locked
from sgprep.store.runner import ordered_map, scan_errors
from sgprep.store.schemas import DINOV2_TABLES, feature_schemas
from sgprep.store.shards import sha256, write_shard
from sgprep.store.stage import Stage, run_stage

#: images per forward pass when ``features.batch_size`` is null
BATCH = {"cpu": 16, "cuda": 64}


@dataclass(frozen=True)
class FeatureJob:
    """Everything :func:`feature_scan` needs; plain data, so it pickles to any worker."""

    cfg: Config
    scan_id: str
    spec: Spec


def feature_scan(job: FeatureJob, threads: int = 1, on_frame=None, on_crops=None) -> dict:
    """Compute and write one scan's two tables; returns its manifest entry. Bad data is reported, not
    raised. ``on_frame()`` / ``on_crops(n)``: called as frames and crops are encoded (a serial run's progress)."""
    report = {"frames": 0, "objects": 0, "views": 0, "error": None}
    with scan_errors(job.scan_id, report, job.cfg.out) as failed:
        tables = scan_tables(job, threads, (on_frame or (lambda: None), on_crops or (lambda n: None)))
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
            "weights_sha256": job.spec.sha256, "precision": job.spec.precision}


def scan_tables(job: FeatureJob, threads: int, progress=(lambda: None, lambda n: None)) -> dict[str, pa.Table]:
    """The ``patch_tokens`` and ``object_embeddings`` tables of one scan."""
    cfg, f = job.cfg, job.cfg.features
    scan = open_dataset(cfg.dataset, cfg.root).scan(job.scan_id)
    kept, views, wanted = _wanted(cfg, job.scan_id)
    _threads(threads)
    model = load_backbone(job.spec)
    frames = [fr for fr in scan.frames() if fr.index in kept or fr.index in wanted]
    res = cfg.project.resolution
    # decoding and cropping in as many threads as this task has cores, 2 per thread queued ahead
    tokens, cls = _encode(model, f, job.scan_id, progress, ordered_map(lambda fr: _prepare(fr, f, fr.index in kept, wanted, res),
                                                             frames, max(1, threads)))
    rows, cols = token_grid(f.resize)
    if set(tokens) != kept:
        raise DataError(f"{cfg.dataset}/patches/part-{job.scan_id}.parquet", f"lists frames "
                        f"{sorted(kept - set(tokens))[:3]} that the scan no longer has",
                        f"rerun `sgprep project --dataset {cfg.dataset}`")
    schemas = feature_schemas(rows * cols + (0 if f.drop_cls else 1), BACKBONES[f.backbone][0],
                              cfg.project.crop_levels, f.dtype, f.keep_levels)
    return {"patch_tokens": _token_table(job.scan_id, tokens, schemas["patch_tokens"]),
            "object_embeddings": _object_table(job.scan_id, views, cls, f, schemas["object_embeddings"])}


def _wanted(cfg: Config, scan_id: str) -> tuple[set, list[dict], dict[int, list]]:
    """What ``project`` asks of one scan: the frames with patch tokens, the ``object_views`` rows, and
    frame → [(object, rank, crop boxes)] of every view."""
    kept = set(_read(cfg, "patches", scan_id, ["frame_idx"]).column("frame_idx").to_pylist())
    views = _read(cfg, "object_views", scan_id).to_pylist()
    wanted: dict[int, list] = {}
    for row in views:
        for rank, v in enumerate(row["views"]):
            wanted.setdefault(v["frame_idx"], []).append((row["object_id"], rank, v["crops"]))
    return kept, views, wanted


def _threads(threads: int) -> None:
    """Let torch use this task's share of the cores (the runner caps BLAS pools to 1 around tasks)."""
    import torch
    from threadpoolctl import threadpool_limits

    threadpool_limits(threads)
    torch.set_num_threads(max(1, threads))


def _prepare(frame, f: FeaturesConfig, tokens: bool, wanted: dict, resolution) -> tuple:
    """(frame index, (h, w, 3) uint8 token pixels or None, turned, [(object, rank, (L, S, S, 3) uint8
    crops)]), decoded ahead. Crop boxes are at ``project``'s ``resolution`` (None: the colour's),
    scaled to the colour. Pixels are normalised on the device (:meth:`Backbone.encode`)."""
    rgb = frame.color()
    turn = frame.sideways and f.upright
    h, w = rgb.shape[:2]
    scale = (1.0, 1.0) if resolution is None else (w / resolution[0], h / resolution[1])
    image = frame_pixels(rgb, f.resize, turn) if tokens else None
    crops = [(oid, rank, crop_pixels(rgb, boxes, scale, turn, f.crop_size))
             for oid, rank, boxes in wanted.get(frame.index, [])]
    return frame.index, image, turn, crops


def _encode(model, f: FeaturesConfig, scan_id: str, progress, prepared) -> tuple[dict, dict]:
    """Run the model over prepared frames in batches of ``batch_size``: frame → (P, D) patch tokens
    in ``patches`` order, (object, rank) → (L, D) CLS tokens of the view's levels. Every batch's
    output is checked finite (a NaN there would otherwise be stored and exit 0)."""
    rows, cols = token_grid(f.resize)
    dtype = np.dtype(f.dtype)
    tokens, cls = {}, {}
    frame_batch, crop_batch = [], []
    batch = f.batch_size or BATCH["cuda" if model.device.startswith("cuda") else "cpu"]

    def finite(out, what):
        if not np.isfinite(out).all():
            fix = "float16 overflowed: --set features.precision=bfloat16 or float32" \
                if model.precision == "float16" else "check the frame and the weights (docs/features.md)"
            raise DataError(f"scan {scan_id}", f"{what} gives NaN or inf features at precision {model.precision}", fix)
        return out

    def flush_frames():
        out = finite(model.encode(np.stack([x for _, x, _ in frame_batch]), f.mean, f.std, f.l2_norm),
                     f"frame {frame_batch[0][0]}" + (f"…{frame_batch[-1][0]}" if len(frame_batch) > 1 else ""))
        for (index, _, turned), t in zip(frame_batch, out):
            grid = to_patch_order(t[1:], rows, cols, turned)
            tokens[index] = (grid if f.drop_cls else np.concatenate([t[:1], grid])).astype(dtype)
            progress[0]()
        frame_batch.clear()

    def flush_crops():
        out = finite(model.encode(np.concatenate([x for _, x in crop_batch]), f.mean, f.std, f.l2_norm,
                                  cls_only=True)[:, 0], f"the crops of objects {sorted({k[0] for k, _ in crop_batch})[:5]}")
        at = 0
        for key, x in crop_batch:
            cls[key] = out[at:at + len(x)]
            at += len(x)
        progress[1](at)
        crop_batch.clear()

    for index, image, turned, crops in prepared:
        if image is not None:
            frame_batch.append((index, image, turned))
        crop_batch.extend(((oid, rank), x) for oid, rank, x in crops)
        if len(frame_batch) >= batch:
            flush_frames()
        if sum(len(x) for _, x in crop_batch) >= batch:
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
    """One scan's rows of ``project``'s ``table``; a missing or unreadable shard fails the scan with
    one line saying to rerun ``project`` (it is that stage's output, not a fault of this one)."""
    path = Path(cfg.out) / cfg.dataset / table / f"part-{scan_id}.parquet"
    fix = f"rerun `sgprep project --dataset {cfg.dataset}`"
    try:
        rows = read_scan(cfg.out, cfg.dataset, table, scan_id, columns)
    except (OSError, pa.ArrowException) as err:
        raise DataError(path, f"is not a readable Parquet shard ({type(err).__name__}: {str(err)[:120]})", fix) from None
    if rows is None:
        raise DataError(path, "is missing", fix)
    return rows


def _require_torch() -> None:
    """The one-line error naming the ``features`` extra when torch or transformers is not installed."""
    try:
        import torch  # noqa: F401  (first: without torch, torch is the one to name)
        import transformers  # noqa: F401
        import safetensors  # noqa: F401
    except ImportError as err:  # not `train`'s hint: this stage needs transformers and safetensors too
        raise DataError((err.name or "torch").partition(".")[0], "is not installed",
                        install_hint("features")) from None


def spec_of(cfg: Config) -> Spec:
    """The backbone a run uses: weights found (never fetched), block and device resolved; the
    precision as asked (``auto`` is resolved by :func:`resolved_precision`)."""
    f = cfg.features
    rows, cols = token_grid(f.resize)
    if (rows, cols) != tuple(cfg.project.patch_grid):
        raise DataError("features.resize", f"{f.resize[0]}×{f.resize[1]} gives a {rows}×{cols} token grid, but "
                        f"project.patch_grid is {cfg.project.patch_grid[0]}×{cfg.project.patch_grid[1]}",
                        "make them agree: 14 px patches over the same grid (docs/features.md)")
    weights = find_weights(f.backbone, f.weights)
    problem = file_problem(weights)
    if problem:
        raise DataError(weights, problem, "pass --weights an existing checkpoint file (docs/features.md)")
    local = cfg.executor == "local"  # a cluster's driver may have no GPU: its workers resolve the device
    device = resolve_device(f.device) if local else f.device
    here = device if local else resolve_device("auto")
    asked = f.precision or ("auto" if here == "cuda" else "float32")
    return Spec(f.backbone, str(weights.resolve()), sha256(weights), default_block(f.backbone, f.block),
                f.facet, device, asked)


def resolved_precision(cfg: Config, spec: Spec, scan_id: str | None, previous: dict, on_note) -> tuple[Spec, dict]:
    """``spec`` with ``auto`` resolved, and what to record of it: the measured calibration of
    :mod:`sgprep.features.precision` on ``scan_id``'s first frames and crops, or the choice an
    earlier run of the same weights and block recorded (so a resumed run keeps its mode)."""
    if spec.precision != "auto":
        return spec, {"precision": spec.precision}
    same = previous.get("weights_sha256") == spec.sha256 and previous.get("block") == spec.block
    if same and previous.get("precision_auto"):
        chosen = previous["precision"]
        on_note and on_note(f"precision auto: {chosen}, as measured by the run that wrote these outputs")
        return replace(spec, precision=chosen), {k: previous[k] for k in ("precision", "precision_auto")}
    here = replace(spec, device=resolve_device("auto") if cfg.executor != "local" else spec.device,
                   precision="float32")
    model = load_backbone(here)
    frames, crops = calibration_batch(cfg, scan_id, BATCH["cuda" if model.device.startswith("cuda") else "cpu"])
    f = cfg.features
    measured = precision.measure(model, frames, crops, f.mean, f.std,
                                 precision.CANDIDATES["cuda" if model.device.startswith("cuda") else "cpu"])
    chosen, why = precision.choose(measured, f.min_cosine)
    on_note and on_note(why)
    record = {"precision": chosen.mode, "precision_auto": {
        "min_cosine": f.min_cosine, "scan_id": scan_id, "frames": len(frames), "crops": len(crops),
        "measured": {m.mode: {"seconds": round(m.seconds, 6), "worst_cosine": m.worst_cosine} for m in measured}}}
    return replace(spec, precision=chosen.mode), record


def calibration_batch(cfg: Config, scan_id: str | None, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(F, h, w, 3) frame and (C, S, S, 3) crop uint8 pixels, F, C ≤ ``size``: the first frames of
    ``scan_id`` with patch tokens and the crops of the first frames with views, as the run makes them."""
    f = cfg.features
    frames, crops = [], []
    if scan_id is not None:
        scan = open_dataset(cfg.dataset, cfg.root).scan(scan_id)
        kept, _, wanted = _wanted(cfg, scan_id)
        for frame in scan.frames():
            if len(frames) >= size and len(crops) >= size:
                break
            if frame.index in kept or frame.index in wanted:
                _, image, _, views = _prepare(frame, f, frame.index in kept and len(frames) < size, wanted,
                                              cfg.project.resolution)
                frames += [] if image is None else [image]
                crops += [c for *_, x in views for c in x][:max(0, size - len(crops))]
    none = np.zeros((0, 14, 14, 3), np.uint8)
    return np.stack(frames) if frames else none, np.stack(crops) if crops else none


def run(cfg: Config, on_scan=None, force: bool = False, on_note=None, **progress) -> tuple[Path, list[dict]]:
    """The features of every selected scan ``project`` wrote, resuming: a scan is recomputed when its
    frames or its ``patches``/``object_views`` shards changed; other settings or weights are refused
    (or replaced with ``--force``). ``progress``: ``on_frame``/``on_crops`` of :func:`feature_scan`."""
    _require_torch()
    spec = spec_of(cfg)
    with locked(cfg.out):
        splits, scans = select_scans(cfg)
        projected = Manifest(cfg.out, cfg.dataset, "project").section.get("scans", {})
        scans = [s for s in scans if s in projected and not projected[s]["report"]["error"]]
        # then this process runs the scans, with the model it builds here
        serial = cfg.executor == "local" and min(cfg.jobs, len(scans)) <= 1
        # a bad weights file fails here, once, before any scan; only a serial run keeps a model
        load_backbone(spec) if serial else check_weights(spec)
        previous = {} if force else Manifest(cfg.out, cfg.dataset, "dinov2").section
        spec, record = resolved_precision(cfg, spec, scans[0] if scans else None, previous, on_note)
        if not serial:  # the workers build their own models: this process keeps none (N models for --jobs N)
            release_backbones()
        f = cfg.features.model_dump(mode="json", exclude={"weights", "device", "batch_size", "precision",
                                                          "min_cosine"})
        settings = settings_hash({"features": f, "block": spec.block, "weights": spec.sha256,
                                  "project": cfg.project.model_dump(mode="json"),
                                  **({} if spec.precision == "float32" else {"precision": spec.precision})})
        stage = Stage("dinov2", DINOV2_TABLES, settings, feature_scan, lambda s: FeatureJob(cfg, s, spec),
                      inputs=lambda s: " ".join(projected[s]["shards"][t]["sha256"] for t in ("patches", "object_views")),
                      extra={"backbone": spec.backbone, "block": spec.block, "weights": spec.weights,
                             "weights_sha256": spec.sha256, "precision_auto": None, **record},
                      gpus=1.0 if cfg.features.device == "cuda" else 0.0)
        return run_stage(cfg, stage, splits, scans, on_scan, force, on_note, **progress)
