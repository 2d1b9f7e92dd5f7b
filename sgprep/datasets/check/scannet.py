"""``sgprep check`` for ScanNet v2: label TSV, every scan's files, ``.sens`` integrity, annotation invariants."""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from sgprep.datasets.check.report import Collector, Report, check_frames
from sgprep.datasets.scannet import ScanNet, ScanNetScan


def check_scannet(root: str | Path, on_scan: Callable[[str], None] | None = None, quick: bool = False,
                  on_frame: Callable[[], None] | None = None) -> Report:
    """Check a ScanNet root: label TSV, every scan's files and frames (``quick``: the first and last of
    each scan), ``.sens`` integrity and annotation invariants."""
    report = Report("scannet", str(root))
    c = Collector(report)
    ds = c.run("missing-file", ScanNet, root)
    if ds is None:
        return report
    if c.run("labels", lambda: ds.label_map) is None:
        return report
    for entry in ds.ignored():
        c.add("misnamed", entry, "is not a sceneXXXX_YY folder: no stage reads it", "rename it sceneXXXX_YY")
    # an unreadable folder: that scan's error
    c.each_scan(ds, "scan-folder", lambda scan: _check_scannet_scan(scan, c, quick, on_frame), on_scan)
    if not report.scans:
        c.add("missing-file", ds.root / "scans", "holds no sceneXXXX_YY folders", "download the scans")
    return report


def _required(scan: ScanNetScan) -> Iterator[Path]:
    for suffix in (".txt", "_vh_clean_2.ply", "_vh_clean_2.labels.ply", "_vh_clean_2.0.010000.segs.json",
                   ".aggregation.json"):
        yield scan.path(suffix)


def _check_scannet_scan(scan: ScanNetScan, c: Collector, quick: bool, on_frame) -> None:
    for path in _required(scan):
        if not path.is_file():
            c.add("missing-file", path, "is missing", "re-download it with ScanNet's download script")
    if not scan.has_sens and not scan.has_export:
        c.add("missing-file", scan.path(".sens"), "is missing and there is no SensReader export", "download the .sens")
    else:
        c.run("frames", lambda: _check_scannet_frames(scan, c, quick, on_frame))
    if all(p.is_file() for p in _required(scan)):
        c.run("mesh", lambda: _check_scannet_annotation(scan, c))


def _check_scannet_frames(scan: ScanNetScan, c: Collector, quick: bool, on_frame) -> None:
    if scan.has_sens:
        meta, h, where = scan.meta(), scan.sens.header, scan.path(".sens")
        if (str(h.color_width), str(h.color_height)) != (meta.get("colorWidth"), meta.get("colorHeight")):
            c.add("frames", where, f"colour size {h.color_width}×{h.color_height} differs from {scan.path('.txt').name}",
                  "use the .sens and .txt of the same scan")
        if meta.get("numColorFrames") not in (None, str(h.num_frames)):
            c.add("frames", where, f"holds {h.num_frames} frames, {scan.path('.txt').name} says "
                  f"{meta['numColorFrames']}", "re-download the .sens")
    elif stray := scan.stray_frames():
        c.add("frame-count", scan.folder, f"holds exported files of {len(stray)} frame(s) beyond the scan's frame count "
              f"(e.g. frame {stray[0]}): no stage reads them", "remove them or fix numColorFrames")
    c.report.frames += check_frames(scan, c, quick, on_frame)


def _check_scannet_annotation(scan: ScanNetScan, c: Collector) -> None:
    agg_path = scan.path(".aggregation.json")
    groups = scan.seg_groups()
    owner: dict[int, int] = {}
    for g in groups:
        if g.get("id", g["objectId"]) != g["objectId"]:
            c.add("aggregation", agg_path, f"segGroup id {g['id']} has objectId {g['objectId']}", "they must agree")
        for s in g["segments"]:
            if s in owner:
                c.add("aggregation", agg_path, f"segment {s} belongs to objects {owner[s]} and {g['objectId']}",
                      "segments must be disjoint (3DSSG rejects duplicate vertices)")
            owner[s] = int(g["objectId"])
    mesh = c.run("labels", scan.mesh)
    if mesh is None:
        return
    known = set(np.unique(mesh.segments).tolist())
    dangling = sorted(set(owner) - known)
    if dangling:
        c.add("aggregation", agg_path, f"references segment(s) {dangling[:8]} absent from the segs file",
              "use the aggregation and segs files of the same scan")
    objects = scan.objects()
    sel = mesh.instance > 0
    want = np.array([0] + [objects[i].nyu40 if i in objects else 0 for i in range(1, int(mesh.instance.max()) + 1)])
    wrong = np.unique(mesh.instance[sel][want[mesh.instance[sel]] != mesh.nyu40[sel]])
    if len(wrong):
        c.add("labels", scan.path("_vh_clean_2.labels.ply"), f"nyu40 'label' of object(s) "
              f"{[int(w) - 1 for w in wrong[:8]]} disagrees with the TSV mapping of their raw category",
              "use the labels PLY and TSV of the same ScanNet release")
    if mesh.nyu40.max() > 40:
        c.add("labels", scan.path("_vh_clean_2.labels.ply"), f"has label {int(mesh.nyu40.max())} outside 0-40",
              "labels must be nyu40 ids")
