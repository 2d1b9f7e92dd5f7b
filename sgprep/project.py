"""``sgprep project``: instance meshes → per-frame patch labels, visibility, top-K views, temporal
correspondences, pose QA, as Parquet shards plus a manifest.

:func:`project_scan` is the unit of work: one scan, paths in, shard paths out, no shared state, so
any executor (joblib/loky here, Dask or Ray through ``joblib.parallel_config``) can run it.
"""

from __future__ import annotations

import hashlib
import json
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import pyarrow as pa

from sgprep import __version__
from sgprep import raster
from sgprep.config import Config
from sgprep.engines import make_engine
from sgprep.errors import DataError
from sgprep.geometry import Camera
from sgprep.images import encode_png
from sgprep.patches import frame_stats, patch_index
from sgprep.pipeline import open_dataset
from sgprep.shards import schemas, write_shard
from sgprep.views import crop_boxes, top_k, upright_boxes

MAX_ID = 65535  # ids are uint16 in the shards, as in the 3RScan PLY


def face_labels(instance: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) instance of each triangle: the majority of its three vertices, else its first vertex.

    (SceneGraphLoc takes the first vertex always; the two differ only on triangles straddling objects.)
    """
    a, b, c = instance[faces[:, 0]], instance[faces[:, 1]], instance[faces[:, 2]]
    return np.where(b == c, b, a)


def config_hash(cfg: Config) -> str:
    """Hash of every setting that shapes the products: the dataset and the ``project`` section
    (not the data location, output folder, split selection or executor)."""
    product = {"dataset": cfg.dataset, **cfg.project.model_dump(mode="json")}
    return hashlib.sha256(json.dumps(product, sort_keys=True).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class ScanJob:
    """Everything :func:`project_scan` needs; plain data, so it pickles to any worker."""

    cfg: Config
    scan_id: str
    metadata: dict


def _cameras(scan, cfg: Config) -> tuple[Camera, Camera]:
    if cfg.dataset == "3rscan":
        info = scan.info()
        color, depth = info.color_camera, info.depth_camera
    else:
        color, depth = scan.cameras()
    if cfg.project.resolution is not None:
        color = color.scaled(*cfg.project.resolution)
    return color, depth


def project_scan(job: ScanJob, on_frame: Callable[[], None] | None = None, threads: int = 1) -> dict:
    """Project one scan and write its shards; returns its manifest entry (shards + report).

    Bad data never raises: a scan that cannot be read is reported with the reason, bad frames are
    skipped and counted.
    """
    report: dict = {"frames": 0, "projected": 0, "skipped": {}, "never_visible": [], "error": None}
    try:
        return _project(job, report, on_frame, threads)
    except DataError as err:
        report["error"] = str(err)
        return {"scan_id": job.scan_id, "shards": {}, "report": report}


class _Projector:
    """One scan's mesh and cameras, ready to turn a frame into its products (thread-safe)."""

    def __init__(self, scan, cfg: Config, threads: int):
        p = self.p = cfg.project
        mesh = scan.mesh()
        instance = mesh.instance.astype(np.int64)
        if instance.max(initial=0) > MAX_ID:
            raise DataError(scan.folder, f"has instance ids above {MAX_ID}", "such ids do not fit the uint16 shards")
        # Triangles grouped by object (stable), so the visibility pass counts each object's pixels once.
        labels = face_labels(instance, mesh.faces)
        order = np.argsort(labels, kind="stable")
        self.points, self.faces, self.tri_label = mesh.points, np.ascontiguousarray(mesh.faces[order]), labels[order]
        self.lut = np.append(self.tri_label, 0).astype(np.uint16)  # face −1 (a miss) reads 0
        self.n_ids = int(instance.max(initial=0)) + 1
        self.color_cam, self.depth_cam = _cameras(scan, cfg)
        self.vis_cam = self.color_cam.scaled(max(1, round(self.color_cam.width * p.visibility_scale)),
                                             max(1, round(self.color_cam.height * p.visibility_scale)))
        # Each frame is projected once by the z-buffer's projection step; it also feeds the visibility
        # pass. --engine embree only changes who renders the full-resolution id and depth maps.
        self.embree = make_engine("embree", self.points, self.faces) if p.engine == "embree" else None
        rows, cols = p.patch_grid
        self.patch = patch_index(self.color_cam.height, self.color_cam.width, rows, cols)
        self.area = np.bincount(self.patch.ravel(), minlength=rows * cols)
        self.parallel_kernels = threads == 1  # frames in threads: each frame single-threaded
        self.mesh = mesh

    def __call__(self, frame) -> dict:
        p, cam = self.p, self.color_cam
        if frame.pose_problem:
            return {"skip": "invalid pose"}
        tris = raster.screen_triangles(self.points, self.faces, cam.K, frame.pose, cam.width, cam.height)
        face, depth = self.embree.render(cam, frame.pose) if self.embree else \
            raster.zbuffer(tris, cam.width, cam.height, parallel=self.parallel_kernels)
        ids = self.lut[face]
        st = frame_stats(ids, self.patch, len(self.area), p.patch_rule, p.patch_threshold, self.area)
        seen, cover = raster.visibility(tris, self.tri_label[tris[:, 9].astype(np.int64)], self.n_ids, cam,
                                        self.vis_cam)
        oid = st.object_ids.astype(np.int64)
        with np.errstate(invalid="ignore", divide="ignore"):
            visibility = np.where(cover[oid] > 0, seen[oid] / cover[oid], np.nan).astype(np.float32)
        qa = _depth_qa(frame, depth, cam, self.depth_cam, p.depth_tolerance_m)
        return {"stats": st, "visibility": visibility, "qa": qa, "labelled": float(np.count_nonzero(ids)) / ids.size,
                "png16": encode_png(ids) if p.save_id_maps else None}


def _ordered_map(fn, items, threads: int) -> Iterator:
    """``map(fn, items)`` over ``threads`` threads, in order, holding at most 2·threads results."""
    if threads == 1:
        yield from map(fn, items)
        return
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(threads) as pool:
        pending: deque = deque()
        for item in items:
            pending.append(pool.submit(fn, item))
            if len(pending) >= 2 * threads:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()


def _project(job: ScanJob, report: dict, on_frame, threads: int = 1) -> dict:
    cfg = job.cfg
    scan = open_dataset(cfg).scan(job.scan_id)
    proj = _Projector(scan, cfg, threads)
    frames, patches, objects, id_maps = (defaultdict(list) for _ in range(4))
    skipped: dict[str, list[int]] = defaultdict(list)
    todo = list(_frames(scan, cfg.project.frame_step, skipped))
    for frame, out in zip(todo, _ordered_map(proj, todo, threads)):
        report["frames"] += 1
        if on_frame:
            on_frame()
        if "skip" in out:
            skipped[out["skip"]].append(frame.index)
            continue
        st = out["stats"]
        if out["qa"] is None:
            skipped["unreadable depth (no pose QA)"].append(frame.index)
        qa = out["qa"] or (None, None, None)
        report["projected"] += 1
        frames["frame_idx"].append(frame.index)
        frames["pose"].append(frame.pose.reshape(-1))
        frames["visible_objects"].append(len(st.object_ids))
        frames["labelled_fraction"].append(out["labelled"])
        for k, v in zip(("depth_valid_fraction", "depth_agreement", "depth_median_error_m"), qa):
            frames[k].append(v)
        patches["frame_idx"].append(frame.index)
        patches["labels"].append(st.labels)
        patches["coverage"].append(st.coverage)
        objects["frame_idx"].append(np.full(len(st.object_ids), frame.index, np.int32))
        objects["object_id"].append(st.object_ids)
        objects["pixels"].append(st.pixels.astype(np.int32))
        objects["bbox"].append(st.boxes.astype(np.int32))
        objects["visibility"].append(out["visibility"])
        if out["png16"] is not None:
            id_maps["frame_idx"].append(frame.index)
            id_maps["png16"].append(out["png16"])
    report["skipped"] = {k: v for k, v in sorted(skipped.items())}
    return _write(job, scan, proj.mesh, proj.color_cam, frames, patches, objects, id_maps, report)


def _frames(scan, step: int, skipped: dict) -> Iterator:
    """The scan's frames at ``step``; frames whose files cannot be read are skipped and recorded."""
    it = scan.frames()
    while True:
        try:
            frame = next(it)
        except StopIteration:
            return
        except DataError as err:  # a pose file that is not a matrix: skip it, keep streaming
            skipped["unreadable"].append(str(err))
            continue
        if frame.index % step == 0:
            yield frame


def _depth_qa(frame, rendered: np.ndarray, color_cam: Camera, depth_cam: Camera, tolerance: float) -> tuple | None:
    """(valid fraction, agreement within tolerance, median |error|) of rendered vs sensor depth;
    None when the depth image cannot be read.

    The rendered depth at each depth pixel is the full-resolution render's at the nearest colour
    pixel centre (≤ 0.5 colour px away: exact on surfaces, approximate only on depth edges).
    """
    try:
        sensor = frame.depth_m()
    except DataError:
        return None
    v, u = np.mgrid[0:depth_cam.height, 0:depth_cam.width]
    uc = np.rint(color_cam.fx * (u - depth_cam.cx) / depth_cam.fx + color_cam.cx).astype(np.int64)
    vc = np.rint(color_cam.fy * (v - depth_cam.cy) / depth_cam.fy + color_cam.cy).astype(np.int64)
    inside = (uc >= 0) & (uc < color_cam.width) & (vc >= 0) & (vc < color_cam.height)
    at = np.zeros(sensor.shape, np.float32)
    at[inside] = rendered[vc[inside], uc[inside]]
    valid = (sensor > 0) & (at > 0)
    if not valid.any():
        return 0.0, None, None
    err = np.abs(at[valid] - sensor[valid])
    return float(valid.mean()), float((err < tolerance).mean()), float(np.median(err))


def _fsl(values, width: int, dtype) -> pa.FixedSizeListArray:
    """Rows of ``width`` numbers → a fixed-size list column (works for zero rows too)."""
    return pa.FixedSizeListArray.from_arrays(pa.array(np.asarray(values, dtype).reshape(-1)), width)


def _concat(parts: list, dtype, width: int | None = None) -> np.ndarray:
    shape = (0,) if width is None else (0, width)
    return np.concatenate(parts).astype(dtype) if parts else np.zeros(shape, dtype)


def _write(job, scan, mesh, cam: Camera, frames, patches, objects, id_maps, report) -> dict:
    cfg, p = job.cfg, job.cfg.project
    sch = schemas(cfg.dataset, p.patch_grid[0] * p.patch_grid[1], p.crop_levels)
    scan_id, n, cells = job.scan_id, len(frames["frame_idx"]), p.patch_grid[0] * p.patch_grid[1]
    columns = {k: frames[k] for k in sch["frames"].names}
    columns.update(scan_id=[scan_id] * n, pose=_fsl(frames["pose"], 16, np.float64))
    tables = {"frames": pa.table(columns, sch["frames"])}
    labels = np.asarray(patches["labels"], np.uint16).reshape(n, cells)
    patch_cols = {"scan_id": [scan_id] * n, "frame_idx": patches["frame_idx"], "labels": _fsl(labels, cells, np.uint16),
                  "coverage": _fsl(patches["coverage"], cells, np.float32)}
    reference_ids = None
    if cfg.dataset == "3rscan":
        # The temporal loss needs a rescan's patches against the reference's objects: new objects → 0.
        ref = scan if scan.is_reference else scan.dataset.scan(scan.reference_id)
        reference_ids = set(ref.objects())
        known = np.isin(labels, sorted(reference_ids))
        patch_cols["labels_reference"] = _fsl(np.where(known, labels, 0), cells, np.uint16)
    tables["patches"] = pa.table(patch_cols, sch["patches"])
    fo = {"frame_idx": _concat(objects["frame_idx"], np.int32), "object_id": _concat(objects["object_id"], np.uint16),
          "pixels": _concat(objects["pixels"], np.int32), "bbox": _concat(objects["bbox"], np.int32, 4),
          "visibility": _concat(objects["visibility"], np.float32)}
    m = len(fo["object_id"])
    tables["frame_objects"] = pa.table({"scan_id": [scan_id] * m, **fo, "bbox": _fsl(fo["bbox"], 4, np.int32),
                                        "visibility": pa.array(fo["visibility"], from_pandas=True)},
                                       sch["frame_objects"])
    tables["object_views"] = _object_views(scan_id, fo, cam, cfg, sch, mesh, report)
    tables["correspondences"] = _correspondences(scan, scan_id, mesh, reference_ids, cfg, sch)
    if p.save_id_maps:
        k = len(id_maps["frame_idx"])
        tables["id_maps"] = pa.table({"scan_id": [scan_id] * k, "frame_idx": id_maps["frame_idx"],
                                      "width": [cam.width] * k, "height": [cam.height] * k,
                                      "png16": id_maps["png16"]}, sch["id_maps"])
    shards = {}
    for name, table in tables.items():
        path = Path(cfg.out) / cfg.dataset / name / f"part-{scan_id}.parquet"
        entry = write_shard(table, path, {**job.metadata, "table": name})
        shards[name] = {"path": str(path.relative_to(Path(cfg.out))), **entry}
    return {"scan_id": scan_id, "shards": shards, "report": report}


def _object_views(scan_id, fo, cam: Camera, cfg: Config, sch, mesh, report) -> pa.Table:
    p = cfg.project
    vis = np.nan_to_num(fo["visibility"], nan=0.0)  # unknown visibility (too small at the reduced scale) = 0
    best = top_k(fo["object_id"], fo["frame_idx"], fo["pixels"], vis, p.top_k, p.min_pixels, p.min_visibility)
    present = set(np.unique(mesh.instance).tolist()) - {0}
    report["never_visible"] = sorted(present - set(best))
    boxes = fo["bbox"]
    sideways = cfg.dataset == "3rscan"
    rows_obj, rows_views = [], []
    for oid in sorted(best):
        views = []
        for r in best[oid]:
            crops = crop_boxes(boxes[r], cam.width, cam.height, p.crop_levels, p.crop_expansion)
            up = upright_boxes(crops, cam.height) if sideways else crops
            views.append({"frame_idx": int(fo["frame_idx"][r]), "pixels": int(fo["pixels"][r]),
                          "visibility": None if np.isnan(fo["visibility"][r]) else float(fo["visibility"][r]),
                          "crops": crops.tolist(), "crops_upright": up.tolist()})
        rows_obj.append(oid)
        rows_views.append(views)
    return pa.table({"scan_id": [scan_id] * len(rows_obj), "object_id": pa.array(rows_obj, pa.uint16()),
                     "views": pa.array(rows_views, sch["object_views"].field("views").type)}, sch["object_views"])


def _correspondences(scan, scan_id, mesh, reference_ids, cfg: Config, sch) -> pa.Table:
    if cfg.dataset == "scannet":
        room = scan.dataset.rooms()[scan.room_id]
        return pa.table({"scan_id": [scan_id], "room_id": [scan.room_id], "room_scans": [room]}, sch["correspondences"])
    in_scan = set(np.unique(mesh.instance).tolist()) - {0}
    rigid = {r.instance_rescan: r for r in scan.rigid}
    rows = defaultdict(list)
    for oid in sorted(in_scan | reference_ids):
        if scan.is_reference:
            change = "unchanged"
        elif oid in scan.removed or oid not in in_scan:
            change = "removed"
        elif oid not in reference_ids:
            change = "new"
        elif oid in rigid:
            change = "rigid"
        elif oid in scan.nonrigid:
            change = "nonrigid"
        else:
            change = "unchanged"
        rows["object_id"].append(oid)
        rows["change"].append(change)
        rows["in_reference"].append(oid in reference_ids)
        rows["in_scan"].append(oid in in_scan)
        rows["rescan_to_reference"].append(rigid[oid].rescan_to_reference.reshape(-1).tolist() if oid in rigid else None)
        rows["symmetry"].append(rigid[oid].symmetry if oid in rigid else None)
    k = len(rows["object_id"])
    return pa.table({"scan_id": [scan_id] * k, "reference_id": [scan.reference_id] * k, **rows},
                    sch["correspondences"])


def run_metadata(cfg: Config) -> dict:
    """Schema metadata every shard of a run carries."""
    p = cfg.project
    return {"sgprep_version": __version__, "dataset": cfg.dataset, "engine": p.engine,
            "patch_grid": list(p.patch_grid), "patch_rule": p.patch_rule, "patch_threshold": p.patch_threshold,
            "resolution": list(p.resolution) if p.resolution else "native", "config_hash": config_hash(cfg),
            "orientation": "raw sideways (upright = rotate 90° clockwise)" if cfg.dataset == "3rscan" else "upright",
            "id_zero": "unannotated or no surface"}


def run(cfg: Config, on_scan: Callable[[dict], None] | None = None,
        on_frame: Callable[[], None] | None = None) -> tuple[Path, list[dict]]:
    """Project every selected scan (``cfg.jobs`` processes) and write the manifest."""
    from sgprep.pipeline import run_scans, select_scans, write_manifest

    splits, scans = select_scans(cfg)
    meta = run_metadata(cfg)
    results = run_scans(project_scan, [ScanJob(cfg, s, meta) for s in scans], cfg.jobs, on_scan, on_frame=on_frame)
    return write_manifest(cfg, "project", splits, results, {"config_hash": config_hash(cfg)}), results
