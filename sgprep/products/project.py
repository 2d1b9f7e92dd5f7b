"""``sgprep project``: orchestration only. For every selected scan, project its frames
(:mod:`.frame`), gather the rows (:mod:`.tables`), add top-K views (:mod:`.views`) and temporal
correspondences (:mod:`.temporal`), and write the scan's shards; then the manifest.

:func:`project_scan` is the unit of work: one scan, paths in, shard paths out, no shared state, so
any executor can run it.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from sgprep import __version__
from sgprep.config import Config
from sgprep.datasets import open_dataset, reader, select_scans
from sgprep.datasets.base import Scan
from sgprep.datasets.frames import NO_DEPTH_QA
from sgprep.products.frame import FrameProjector
from sgprep.products.tables import FrameRows
from sgprep.products.temporal import correspondences, renames
from sgprep.products.views import object_views
from sgprep.store.manifest import config_hash
from sgprep.store.output import locked
from sgprep.store.runner import ordered_map, scan_errors
from sgprep.store.schemas import PROJECT_TABLES, project_schemas
from sgprep.store.stage import Stage, run_stage
from sgprep.store.shards import write_shard


@dataclass(frozen=True)
class ScanJob:
    """Everything :func:`project_scan` needs; plain data, so it pickles to any worker."""

    cfg: Config
    scan_id: str
    metadata: dict


def project_scan(job: ScanJob, on_frame: Callable[[], None] | None = None, threads: int = 1) -> dict:
    """Project one scan and write its shards; returns its manifest entry (shards + report).

    Bad data never raises: a scan that cannot be read is reported with the reason, bad frames are
    skipped and counted.
    """
    report: dict = {"frames": 0, "projected": 0, "skipped": {}, "never_visible": [], "error": None}
    with scan_errors(job.scan_id, report, job.cfg.out) as failed:
        return _project(job, report, on_frame, threads)
    return failed


def _project(job: ScanJob, report: dict, on_frame, threads: int) -> dict:
    cfg = job.cfg
    scan = open_dataset(cfg.dataset, cfg.root).scan(job.scan_id)
    projector = FrameProjector(scan, cfg.project)
    rows = FrameRows()
    skipped: dict[str, list] = defaultdict(list)
    todo = [frame for frame in scan.frames() if frame.index % cfg.project.frame_step == 0]
    for frame, products in zip(todo, ordered_map(projector, todo, threads)):
        report["frames"] += 1
        if on_frame:
            on_frame()
        if isinstance(products, str):
            skipped[products].append(frame.index)
            continue
        if products.depth_qa is None and projector.depth_cam is not None:
            skipped[NO_DEPTH_QA].append(frame.index)
        report["projected"] += 1
        rows.add(frame, products)
    report["skipped"] = dict(sorted(skipped.items()))
    return _write(job, scan, projector, rows, report)


def _write(job: ScanJob, scan: Scan, projector: FrameProjector, rows: FrameRows, report: dict) -> dict:
    """Assemble the scan's tables and write them as shards."""
    cfg, p = job.cfg, job.cfg.project
    cells = p.patch_grid[0] * p.patch_grid[1]
    reference = scan.reference()
    schemas = project_schemas(reference is not None, cells, p.crop_levels)
    reference_ids = None if reference is None else set(reference.objects())
    objects = rows.frame_objects()
    tables = rows.tables(job.scan_id, schemas, cells, reference_ids, renames(scan.changes()), objects)
    views = object_views(job.scan_id, objects, projector.color_cam, p, scan.dataset.sideways, schemas["object_views"])
    report["never_visible"] = sorted(projector.mesh_ids - set(views.column("object_id").to_pylist()))
    tables["object_views"] = views
    tables["correspondences"] = correspondences(scan, reference, projector.mesh_ids, reference_ids,
                                                schemas["correspondences"])
    if p.save_id_maps:
        tables["id_maps"] = rows.id_maps_table(job.scan_id, projector.color_cam, schemas["id_maps"])
    shards = {}
    for name, table in tables.items():
        path = Path(cfg.out) / cfg.dataset / name / f"part-{job.scan_id}.parquet"
        entry = write_shard(table, path, {**job.metadata, "table": name})
        shards[name] = {"path": str(path.relative_to(Path(cfg.out))), **entry}
    return {"scan_id": job.scan_id, "shards": shards, "report": report}


def run_metadata(cfg: Config) -> dict:
    """Schema metadata every shard of a run carries."""
    p = cfg.project
    sideways = reader(cfg.dataset).sideways
    return {"sgprep_version": __version__, "dataset": cfg.dataset, "engine": p.engine,
            "patch_grid": list(p.patch_grid), "patch_rule": p.patch_rule, "patch_threshold": p.patch_threshold,
            "resolution": list(p.resolution) if p.resolution else "native", "config_hash": config_hash(cfg),
            "orientation": "raw sideways (upright = rotate 90° clockwise)" if sideways else "upright",
            "id_zero": "unannotated or no surface"}


def run(cfg: Config, on_scan: Callable[[dict], None] | None = None, on_frame: Callable[[], None] | None = None,
        force: bool = False, on_note: Callable[[str], None] | None = None) -> tuple[Path, list[dict]]:
    """Project every selected scan (``cfg.jobs`` processes), resuming: scans whose shards are complete
    and made from the same inputs under the same settings are kept (``force`` recomputes them)."""
    with locked(cfg.out):
        splits, scans = select_scans(cfg)
        meta = run_metadata(cfg)
        stage = Stage("project", PROJECT_TABLES, config_hash(cfg), project_scan, lambda s: ScanJob(cfg, s, meta))
        return run_stage(cfg, stage, splits, scans, on_scan, force, on_note, on_frame=on_frame)
