"""``sgprep check``: validate a dataset before any long job, reporting every problem with its file.

Each finding names the file, what is wrong and what to do. A dataset is clean when there are no
findings; the CLI exits non-zero otherwise.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from sgprep import rscan as R
from sgprep.errors import DataError
from sgprep.geometry import matrix_from_column_major, rigid_problem
from sgprep.rscan import RScan, RScanScan
from sgprep.scannet import ScanNet, ScanNetScan
from sgprep.text import load_json


@dataclass(frozen=True)
class Finding:
    """One problem: which ``check`` found it, the file, what is wrong and how to fix it."""

    check: str
    path: str
    problem: str
    fix: str = ""

    def __str__(self) -> str:
        return f"[{self.check}] {self.path}: {self.problem}" + (f". {self.fix}" if self.fix else "")


@dataclass
class Report:
    dataset: str
    root: str
    scans: int = 0
    findings: list[Finding] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.findings

    def counts(self) -> dict[str, int]:
        return dict(sorted(Counter(f.check for f in self.findings).items()))

    def to_json(self) -> str:
        return json.dumps({"dataset": self.dataset, "root": self.root, "scans": self.scans, "ok": self.ok,
                           "counts": self.counts(), "findings": [asdict(f) for f in self.findings]}, indent=1)


def _frames_text(indices: list[int]) -> str:
    head = ", ".join(map(str, indices[:8]))
    return head + (f" … ({len(indices)} in all)" if len(indices) > 8 else "")


class _Collector:
    """Runs check steps, turning a raised DataError into a finding so one bad file never hides the rest."""

    def __init__(self, report: Report):
        self.report = report

    def add(self, check: str, path, problem: str, fix: str = "") -> None:
        # a missing file is met by several checks: say it once
        if all((f.path, f.problem) != (str(path), problem) for f in self.report.findings):
            self.report.findings.append(Finding(check, str(path), problem, fix))

    def run(self, check: str, step: Callable[[], object]):
        try:
            return step()
        except DataError as err:
            kind = "truncated" if "truncated" in err.problem or "not a readable zip" in err.problem else (
                "missing-file" if err.problem.startswith("is missing") else check)
            self.add(kind, err.path, err.problem, err.fix)
            return None


# ---------------------------------------------------------------------------------------------
# 3RScan
# ---------------------------------------------------------------------------------------------
def check_rscan(root: str | Path, on_scan: Callable[[str], None] | None = None) -> Report:
    """Check a 3RScan(+3DSSG) root: dataset files, every scan's files, and all cross-file invariants."""
    report = Report("3rscan", str(root))
    c = _Collector(report)
    try:
        ds = RScan(root)
    except DataError as err:
        c.add("missing-file", err.path, err.problem, err.fix)
        return report
    for name in (R.META_FILE, R.OBJECTS_FILE, R.RELATIONSHIPS_FILE):
        c.run("json", lambda name=name: load_json(ds.root / name))
    if report.findings:
        return report
    predicates = c.run("predicates", lambda: ds.predicates) or []
    _check_alignment(ds, c)
    for scan_id in ds.scan_ids():
        scan = ds.scan(scan_id)
        report.scans += 1
        _check_rscan_scan(scan, predicates, c)
        if on_scan:
            on_scan(scan_id)
    return report


def _check_alignment(ds: RScan, c: _Collector) -> None:
    meta = ds.root / R.META_FILE
    for scene in ds.meta:
        ref_objects = {int(o["id"]) for o in ds._objects.get(scene["reference"], [])}
        for rescan in scene.get("scans", []):
            sid = rescan["reference"]
            if "transform" not in rescan:
                if scene.get("type") != "test":
                    c.add("transform", meta, f"rescan {sid} has no 'transform'",
                          "only hidden-test rescans may lack it; re-download 3RScan.json")
                continue
            problem = rigid_problem(matrix_from_column_major(rescan["transform"]))
            if problem:
                c.add("transform", meta, f"rescan {sid}: transform (read column-major) {problem}",
                      "store the 16 numbers column-major, translation at indices 12-14, in metres")
            for r in rescan.get("rigid", []):
                problem = rigid_problem(matrix_from_column_major(r["transform"]))
                if problem:
                    c.add("transform", meta, f"rescan {sid}: rigid transform of instance "
                          f"{r.get('instance_reference')} {problem}", "store it column-major")
            listed = {int(r["instance_reference"]) for r in rescan.get("rigid", [])}
            listed |= {int(i) for i in rescan.get("removed", []) + rescan.get("nonrigid", [])}
            unknown = sorted(listed - ref_objects)
            if unknown and ref_objects:
                c.add("unknown-instance", meta, f"rescan {sid} lists changes of instances {unknown} that the "
                      f"reference {scene['reference']} does not have", "fix the rigid/removed/nonrigid lists")


def _check_rscan_scan(scan: RScanScan, predicates: list[str], c: _Collector) -> None:
    if not scan.folder.is_dir():
        c.add("missing-file", scan.folder, "is missing (listed in 3RScan.json)", "download this scan")
        return
    hidden_test = scan.split == "test" and not scan.is_reference
    names = [R.OBJ_FILE, R.MTL_FILE, R.TEXTURE_FILE] + ([] if hidden_test else [R.LABELS_FILE, R.SEGS_FILE,
                                                                                R.SEMSEG_FILE])
    for name in names:
        if not scan.path(name).is_file():
            c.add("missing-file", scan.path(name), "is missing", "re-download this scan's files")
    if not scan.path(R.SEQUENCE_ZIP).is_file() and not scan.path(R.SEQUENCE_DIR).is_dir():
        c.add("missing-file", scan.path(R.SEQUENCE_ZIP), "is missing (and there is no sequence/ folder)",
              "download sequence.zip for this scan")
    else:
        c.run("sequence", lambda: _check_sequence(scan, c))
    if scan.path(R.LABELS_FILE).is_file():
        c.run("mesh", lambda: _check_rscan_annotation(scan, predicates, c))


def _check_sequence(scan: RScanScan, c: _Collector) -> None:
    seq = scan.sequence
    info = scan.info()
    indices = scan.frame_indices()
    where = seq.path
    if not indices:
        c.add("frames", where, "has no frames", "re-download sequence.zip")
        return
    gaps = sorted(set(range(indices[-1] + 1)) - set(indices))
    if gaps:
        c.add("frame-gap", where, f"frames are not contiguous: missing frame(s) {_frames_text(gaps)}",
              "re-download sequence.zip; tools stop at the first missing frame")
    if info.num_frames != len(indices):
        c.add("info", where / R.INFO_FILE, f"m_frames.size = {info.num_frames} but there are {len(indices)} frames",
              "fix m_frames.size or restore the missing frames")
    incomplete = [i for i in indices if not {f"frame-{i:06d}.color.jpg", f"frame-{i:06d}.depth.pgm"} <= seq.names]
    if incomplete:
        c.add("frames", where, f"frame(s) {_frames_text(incomplete)} lack a colour or depth image",
              "re-download sequence.zip")
    expected = info.color_camera.scaled(info.depth_camera.width, info.depth_camera.height)
    if np.abs(expected.K - info.depth_camera.K).max() > 1.0:
        c.add("info", where / R.INFO_FILE, "depth intrinsics are not the colour intrinsics scaled to the depth size",
              "check m_calibrationDepthIntrinsic")
    bad = []
    for i in indices:
        pose = c.run("pose", lambda i=i: scan.pose(i))
        if pose is not None and rigid_problem(pose):
            bad.append((i, rigid_problem(pose)))
    if bad:
        kinds = sorted({p for _, p in bad})
        c.add("pose", where, f"frame(s) {_frames_text([i for i, _ in bad])} have unusable poses ({'; '.join(kinds)})",
              "these frames will be skipped; re-export poses if this is unexpected")
    first = [i for i in (indices[0], indices[-1]) if i not in incomplete]
    for i in dict.fromkeys(first):
        color = c.run("frames", lambda i=i: seq.color(i))
        if color is not None and color.shape[:2] != (info.color_camera.height, info.color_camera.width):
            c.add("frames", where, f"frame {i} colour is {color.shape[1]}×{color.shape[0]}, _info.txt says "
                  f"{info.color_camera.width}×{info.color_camera.height}", "re-download sequence.zip")
        depth = c.run("frames", lambda i=i: seq.depth(i))
        if depth is not None and depth.shape != (info.depth_camera.height, info.depth_camera.width):
            c.add("frames", where, f"frame {i} depth is {depth.shape[1]}×{depth.shape[0]}, _info.txt says "
                  f"{info.depth_camera.width}×{info.depth_camera.height}", "re-download sequence.zip")


def _check_rscan_annotation(scan: RScanScan, predicates: list[str], c: _Collector) -> None:
    mesh = scan.mesh()
    ply_path = scan.path(R.LABELS_FILE)
    if scan.path(R.OBJ_FILE).is_file():
        obj = c.run("mesh", scan.obj_mesh)
        if obj is not None:
            v, f = obj
            if len(v) != len(mesh.points) or len(f) != len(mesh.faces):
                c.add("vertex-count", scan.path(R.OBJ_FILE), f"has {len(v)} vertices / {len(f)} faces, the labels "
                      f"PLY has {len(mesh.points)} / {len(mesh.faces)}", "use the v2 files of both (same geometry)")
            elif np.abs(v - mesh.points).max() > 1e-4 or (f != mesh.faces).any():
                c.add("geometry", scan.path(R.OBJ_FILE), "vertices or faces differ from the labels PLY",
                      "use the v2 files of both (same geometry)")
    segments = c.run("segments", scan.segments)
    if segments is not None and len(segments) != len(mesh.points):
        c.add("segments", scan.path(R.SEGS_FILE), f"has {len(segments)} segIndices for {len(mesh.points)} vertices",
              "re-download the segs file of the v2 release")
        segments = None
    objects = c.run("objects", scan.objects)
    if objects is None:
        return
    ids = np.unique(mesh.instance)
    ids = ids[ids > 0]
    unknown = sorted(set(ids.tolist()) - set(objects))
    if unknown:
        c.add("unknown-instance", ply_path, f"instance id(s) {unknown} have no objects.json entry for scan "
              f"{scan.scan_id}", "use the objects.json of the same release")
    _check_colors(scan, mesh, objects, ids, c)
    groups = c.run("semseg", scan.seg_groups)
    if groups is not None:
        _check_groups(scan, mesh, segments, groups, c)
    mapping = scan.dataset.class_mapping
    for oid, o in objects.items():
        if mapping is not None and o.global_id in mapping:
            label, nyu, eig, rio = mapping[o.global_id]
            if (o.label, o.nyu40, o.eigen13, o.rio27) != (label, nyu, eig, rio):
                c.add("labels", scan.dataset.root / R.OBJECTS_FILE, f"scan {scan.scan_id} object {oid} "
                      f"('{o.label}', global id {o.global_id}) disagrees with the mapping CSV", "fix the class ids")
    sel = mesh.instance > 0
    for col, attr in ((mesh.global_id, "global_id"), (mesh.nyu40, "nyu40"), (mesh.eigen13, "eigen13"),
                      (mesh.rio27, "rio27")):
        lut = {oid: getattr(o, attr) for oid, o in objects.items()}
        want = np.array([lut.get(int(i), -1) for i in mesh.instance[sel]])
        wrong = np.unique(mesh.instance[sel][(want != col[sel]) & (want >= 0)])
        if len(wrong):
            c.add("labels", ply_path, f"{attr} of instance(s) {wrong.tolist()[:8]} differs from objects.json",
                  "use the labels PLY and objects.json of the same release")
    rel_file = scan.dataset.root / R.RELATIONSHIPS_FILE
    for rel in scan.relationships():
        missing = [i for i in (rel.subject, rel.object) if i not in objects]
        if missing:
            c.add("relationship", rel_file, f"scan {scan.scan_id}: relationship {[rel.subject, rel.object, rel.predicate]}"
                  f" names unknown object(s) {missing}", "drop it or fix the ids")
        if predicates and (rel.predicate >= len(predicates) or predicates[rel.predicate] != rel.name):
            c.add("predicate", rel_file, f"scan {scan.scan_id}: predicate id {rel.predicate} is not line "
                  f"{rel.predicate} ('{rel.name}') of relationships.txt", "use the relationships.txt of the release")


def _check_colors(scan: RScanScan, mesh, objects, ids, c: _Collector) -> None:
    ply_path = scan.path(R.LABELS_FILE)
    seen: dict[str, int] = {}
    for oid, o in sorted(objects.items()):
        if o.ply_color in seen:
            c.add("color", scan.dataset.root / R.OBJECTS_FILE, f"scan {scan.scan_id}: objects {seen[o.ply_color]} "
                  f"and {oid} share ply_color {o.ply_color}", "colours must be unique per scan (renders decode them)")
        seen[o.ply_color] = oid
    key = mesh.colors.astype(np.int64) @ [65536, 256, 1]
    for oid in ids.tolist():
        o = objects.get(oid)
        if o is None:
            continue
        want = int(o.ply_color.lstrip("#"), 16)
        got = np.unique(key[mesh.instance == oid])
        if len(got) != 1 or got[0] != want:
            c.add("color", ply_path, f"vertices of instance {oid} are coloured "
                  f"{['#%06x' % g for g in got[:3]]}, objects.json ply_color is {o.ply_color}",
                  "use the labels PLY and objects.json of the same release")


def _check_groups(scan: RScanScan, mesh, segments, groups, c: _Collector) -> None:
    path = scan.path(R.SEMSEG_FILE)
    owner: dict[int, int] = {}
    for g in groups:
        gid = int(g["id"])
        if int(g.get("objectId", gid)) != gid:
            c.add("semseg", path, f"segGroup id {gid} has objectId {g.get('objectId')}", "id and objectId must agree")
        for s in g["segments"]:
            if s in owner and owner[s] != gid:
                c.add("semseg", path, f"segment {s} belongs to groups {owner[s]} and {gid}", "segments must be disjoint")
            owner[s] = gid
    ids = set(np.unique(mesh.instance).tolist()) - {0}
    missing = sorted(ids - {int(g["id"]) for g in groups})
    if missing:
        c.add("semseg", path, f"instance id(s) {missing} of the labels PLY have no segGroup", "re-download semseg.v2.json")
    if segments is None:
        return
    uniq, inv = np.unique(segments, return_inverse=True)
    seg_owner = np.array([owner.get(int(s), 0) for s in uniq])
    lut = seg_owner[inv]
    wrong = np.unique(mesh.instance[lut != mesh.instance])
    if len(wrong):
        c.add("semseg", path, f"segGroups do not cover exactly the vertices of instance(s) {wrong.tolist()[:8]}",
              "use the segs and semseg files of the same release")


# ---------------------------------------------------------------------------------------------
# ScanNet
# ---------------------------------------------------------------------------------------------
def check_scannet(root: str | Path, on_scan: Callable[[str], None] | None = None) -> Report:
    """Check a ScanNet root: label TSV, every scan's files, ``.sens`` integrity and annotation invariants."""
    report = Report("scannet", str(root))
    c = _Collector(report)
    try:
        ds = ScanNet(root)
    except DataError as err:
        c.add("missing-file", err.path, err.problem, err.fix)
        return report
    if c.run("labels", lambda: ds.label_map) is None:
        return report
    for scan_id in ds.scan_ids():
        report.scans += 1
        _check_scannet_scan(ds.scan(scan_id), c)
        if on_scan:
            on_scan(scan_id)
    if not report.scans:
        c.add("missing-file", ds.root / "scans", "holds no sceneXXXX_YY folders", "download the scans")
    return report


def _required(scan: ScanNetScan) -> Iterator[Path]:
    for suffix in (".txt", "_vh_clean_2.ply", "_vh_clean_2.labels.ply", "_vh_clean_2.0.010000.segs.json",
                   ".aggregation.json"):
        yield scan.path(suffix)


def _check_scannet_scan(scan: ScanNetScan, c: _Collector) -> None:
    for path in _required(scan):
        if not path.is_file():
            c.add("missing-file", path, "is missing", "re-download it with ScanNet's download script")
    if not scan.has_sens and not scan.has_export:
        c.add("missing-file", scan.path(".sens"), "is missing and there is no SensReader export", "download the .sens")
    else:
        c.run("frames", lambda: _check_scannet_frames(scan, c))
    if all(p.is_file() for p in _required(scan)):
        c.run("mesh", lambda: _check_scannet_annotation(scan, c))


def _check_scannet_frames(scan: ScanNetScan, c: _Collector) -> None:
    meta = scan.meta()
    where = scan.path(".sens") if scan.has_sens else scan.folder / "pose"
    indices = scan.frame_indices()
    color_cam, depth_cam = scan.cameras()
    if scan.has_sens:
        h = scan.sens.header
        if (str(h.color_width), str(h.color_height)) != (meta.get("colorWidth"), meta.get("colorHeight")):
            c.add("frames", where, f"colour size {h.color_width}×{h.color_height} differs from {scan.path('.txt').name}",
                  "use the .sens and .txt of the same scan")
        if meta.get("numColorFrames") not in (None, str(h.num_frames)):
            c.add("frames", where, f"holds {h.num_frames} frames, {scan.path('.txt').name} says "
                  f"{meta['numColorFrames']}", "re-download the .sens")
    else:
        gaps = sorted(set(range(indices[-1] + 1)) - set(indices)) if indices else []
        if gaps:
            c.add("frame-gap", where, f"missing frame(s) {_frames_text(gaps)}", "re-export the frames with SensReader")
        for sub, ext in (("color", "jpg"), ("depth", "png")):
            absent = [i for i in indices if not (scan.folder / sub / f"{i}.{ext}").is_file()]
            if absent:
                c.add("frames", scan.folder / sub, f"lacks frame(s) {_frames_text(absent)}", "re-export with SensReader")
    bad = [i for i in indices if rigid_problem(scan.pose(i))]
    if bad:
        c.add("pose", where, f"frame(s) {_frames_text(bad)} have unusable (NaN/inf or non-rigid) poses",
              "these frames will be skipped (known in real ScanNet scans)")
    if indices:
        frame = next(scan.frames())
        color = frame.color()
        if color.shape[:2] != (color_cam.height, color_cam.width):
            c.add("frames", where, f"colour images are {color.shape[1]}×{color.shape[0]}, expected "
                  f"{color_cam.width}×{color_cam.height}", "re-download the .sens")
        if frame.depth().shape != (depth_cam.height, depth_cam.width):
            c.add("frames", where, "depth images do not match the depth size", "re-download the .sens")


def _check_scannet_annotation(scan: ScanNetScan, c: _Collector) -> None:
    agg_path = scan.path(".aggregation.json")
    groups = load_json(agg_path)["segGroups"]
    owner: dict[int, int] = {}
    for g in groups:
        if int(g["id"]) != int(g["objectId"]):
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
