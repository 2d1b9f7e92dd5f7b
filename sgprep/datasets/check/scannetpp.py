"""``sgprep check`` for ScanNet++: class lists and benchmark map, every scene's files, its frames
(``scannetpp``: the iPhone stream, colour, both ``depth.bin`` encodings, JSON and COLMAP poses,
joined by name; ``scannetpp-dslr``: the DSLR stills, their COLMAP camera and poses) and the
annotation invariants."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from sgprep.datasets.check.report import Collector, Report, check_frames
from sgprep.datasets.scannetpp import (ANNOTATION_FILE, MESH_FILE, POSES_FILE, SEGMENTS_FILE, ScanNetPP,
                                       ScanNetPPScan)
from sgprep.datasets.scannetpp_dslr import IMAGES, REDOWNLOAD, ScanNetPPDslrScan

_REDOWNLOAD = "re-download the scene with the ScanNet++ download script"


def check_scannetpp(root: str | Path, on_scan: Callable[[str], None] | None = None, quick: bool = False,
                    on_frame: Callable[[], None] | None = None, reader: type[ScanNetPP] = ScanNetPP) -> Report:
    """Check a ScanNet++ root: metadata, every scene's files and frames (``quick``: the first and last
    of each scene) of ``reader``'s camera, and its annotation."""
    report = Report(reader.name, str(root))
    c = Collector(report)
    ds = c.run("missing-file", reader, root)
    if ds is None:
        return report
    c.run("labels", ds.validate)
    c.run("splits", ds.splits, "official")  # the split lists every stage reads
    if report.findings:  # no scene can be labelled or split without them
        return report
    for entry in ds.ignored():
        c.add("misnamed", entry, "is not a scene folder (10 hex digits): no stage reads it", "rename or remove it")
    c.each_scan(ds, "scan-folder", lambda scan: _check_scene(scan, c, quick, on_frame), on_scan)
    if not report.scans:
        c.add("missing-file", ds.root / "data", "holds no scene folders", "download the scenes")
    return report


def _check_scene(scan: ScanNetPPScan, c: Collector, quick: bool, on_frame) -> None:
    required = [scan.scans / MESH_FILE, scan.scans / SEGMENTS_FILE, scan.scans / ANNOTATION_FILE]
    for path in required:
        if not path.is_file():
            c.add("missing-file", path, "is missing", _REDOWNLOAD)
    listing = (_dslr_files if isinstance(scan, ScanNetPPDslrScan) else _iphone_files)(scan, c)
    if listing is not None:
        c.run("frames", lambda: _check_stream(scan, c, quick, on_frame, listing))
    if all(p.is_file() for p in required):
        c.run("mesh", lambda: _check_annotation(scan, c))


def _iphone_files(scan: ScanNetPPScan, c: Collector) -> Path | None:
    """Record the iPhone stream's missing files; the file listing its frames, or None if none can be read."""
    for path in (scan.iphone / POSES_FILE, scan.iphone / "depth.bin"):
        if not path.is_file():
            c.add("missing-file", path, "is missing", _REDOWNLOAD)
    if not (scan.iphone / "rgb").is_dir() and not (scan.iphone / "rgb.mkv").is_file():
        c.add("missing-file", scan.iphone / "rgb.mkv", "is missing and no frames are extracted into rgb/",
              "download rgb.mkv, or extract its frames with the toolbox")
        return None
    return scan.iphone / POSES_FILE if (scan.iphone / POSES_FILE).is_file() else None


def _dslr_files(scan: ScanNetPPDslrScan, c: Collector) -> Path | None:
    """Record the DSLR's missing files; ``images.txt``, which lists its frames, or None if it cannot be read."""
    paths = (scan.colmap_cameras, scan.colmap_images)
    for path in paths:
        if not path.is_file():
            c.add("missing-file", path, "is missing", REDOWNLOAD)
    if not (scan.dslr / IMAGES).is_dir():
        c.add("missing-file", scan.dslr / IMAGES, "is missing", REDOWNLOAD)
        return None
    return paths[1] if all(p.is_file() for p in paths) else None


def _check_stream(scan: ScanNetPPScan, c: Collector, quick: bool, on_frame, listing: Path) -> None:
    stray = scan.stray_images()
    if stray:
        c.warn("frame-count", scan.colmap_images, f"registers {len(stray)} image(s) {scan.stray_reason} (e.g. "
               f"{stray[0]}): no stage reads them", scan.stray_fix)
    if not scan.frame_indices():
        c.add("frames", listing, "lists no frame that the pose source holds", _REDOWNLOAD)
        return
    c.report.frames += check_frames(scan, c, quick, on_frame)


def _check_annotation(scan: ScanNetPPScan, c: Collector) -> None:
    path = scan.scans / ANNOTATION_FILE
    for g in scan.seg_groups():
        if g.get("id", g["objectId"]) != g["objectId"]:
            c.add("annotation", path, f"segGroup id {g['id']} has objectId {g['objectId']}", "they must agree")
    objects = c.run("annotation", scan.objects)
    if c.run("labels", scan.mesh) is None or objects is None:
        return
    boxes = c.run("annotation", scan.object_boxes)
    if boxes is not None and set(objects) - set(boxes):
        lacking = sorted(set(objects) - set(boxes))
        c.warn("annotation", path, f"segGroup(s) {lacking[:8]} have no obb: graphs fit their boxes from the points",
               "nothing to do (the toolbox's semantics_2d.py would fail on them)")
