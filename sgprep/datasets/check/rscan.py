"""``sgprep check`` for 3RScan (+3DSSG): dataset files, every scan's files, cross-file invariants."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

import sgprep.datasets.rscan as layout
from sgprep.datasets.base import PREDICATES
from sgprep.datasets.check.report import Collector, Report, check_frames, frames_text
from sgprep.datasets.rscan import RScan, RScanScan
from sgprep.io.images import decode_color
from sgprep.io.text import load_json


def check_rscan(root: str | Path, on_scan: Callable[[str], None] | None = None, quick: bool = False,
                on_frame: Callable[[], None] | None = None) -> Report:
    """Check a 3RScan(+3DSSG) root: dataset files, every scan's files and frames (``quick``: the first
    and last frame of each scan), and all cross-file invariants."""
    report = Report("3rscan", str(root))
    c = Collector(report)
    ds = c.run("missing-file", RScan, root)
    if ds is None:
        return report
    for name in (layout.META_FILE, layout.OBJECTS_FILE, layout.RELATIONSHIPS_FILE):
        c.run("json", lambda name=name: load_json(ds.root / name))
    c.run("json", lambda: (ds.scan_ids(), ds.object_entries(""), ds.relationship_entries("")))
    if report.findings:
        return report
    predicates = c.run("predicates", lambda: ds.predicates) or []
    if predicates and predicates != PREDICATES:
        c.warn("predicates", ds.root / layout.PREDICATES_FILE, f"lists {len(predicates)} predicates that are not "
               f"the 3DSSG release's {len(PREDICATES)}", "sgprep graphs uses this file's list as the vocabulary")
    for folder in ds.ignored():
        c.add("unlisted", folder, "is not a scan of 3RScan.json: no stage reads it", "list it or move it out of the root")
    _check_alignment(ds, c)
    c.each_scan(ds, "scan-entry", lambda scan: _check_rscan_scan(scan, predicates, c, quick, on_frame), on_scan)
    return report


def _check_alignment(ds: RScan, c: Collector) -> None:
    meta = ds.root / layout.META_FILE
    for scene in ds.meta:
        ref_objects = {int(o["id"]) for o in ds.object_entries(scene["reference"]) or []}
        for rescan in scene.get("scans", []):
            sid = rescan["reference"]
            if "transform" not in rescan:
                if scene.get("type") != "test":
                    c.add("transform", meta, f"rescan {sid} has no 'transform'",
                          "only hidden-test rescans may lack it; re-download 3RScan.json")
                continue
            listed = {int(r["instance_reference"]) for r in rescan.get("rigid", [])}
            listed |= {int(i) for i in rescan.get("removed", []) + rescan.get("nonrigid", [])}
            unknown = sorted(listed - ref_objects)
            if unknown and ref_objects:
                c.add("unknown-instance", meta, f"rescan {sid} lists changes of instances {unknown} that the "
                      f"reference {scene['reference']} does not have", "fix the rigid/removed/nonrigid lists")
            own = {int(o["id"]) for o in ds.object_entries(sid) or []}
            moved = sorted({int(r["instance_rescan"]) for r in rescan.get("rigid", [])} - own)
            if moved and own:
                c.add("unknown-instance", meta, f"rescan {sid} lists rigid moves to instances {moved} (instance_rescan) "
                      "that it does not have", "fix the rigid list")


def _check_rscan_scan(scan: RScanScan, predicates: list[str], c: Collector, quick: bool, on_frame) -> None:
    if not scan.folder.is_dir():
        c.add("missing-file", scan.folder, "is missing (listed in 3RScan.json)", "download this scan")
        return
    hidden_test = scan.split == "test" and not scan.is_reference
    names = [layout.OBJ_FILE, layout.MTL_FILE, layout.TEXTURE_FILE] + ([] if hidden_test else [layout.LABELS_FILE, layout.SEGS_FILE,
                                                                                layout.SEMSEG_FILE])
    for name in names:
        if not scan.path(name).is_file():
            c.add("missing-file", scan.path(name), "is missing", "re-download this scan's files")
    if not scan.path(layout.SEQUENCE_ZIP).is_file() and not scan.path(layout.SEQUENCE_DIR).is_dir():
        c.add("missing-file", scan.path(layout.SEQUENCE_ZIP), "is missing (and there is no sequence/ folder)",
              "download sequence.zip for this scan")
    else:
        c.run("sequence", lambda: _check_sequence(scan, c, quick, on_frame))
    if scan.path(layout.LABELS_FILE).is_file():
        c.run("mesh", lambda: _check_rscan_annotation(scan, predicates, c))
    if scan.path(layout.MTL_FILE).is_file() and scan.path(layout.TEXTURE_FILE).is_file():
        c.run("texture", lambda: _check_texture(scan, c))


def _check_texture(scan: RScanScan, c: Collector) -> None:
    """The OBJ's material names its texture, and the texture decodes."""
    mtl = scan.path(layout.MTL_FILE).read_text(errors="replace")
    if f"map_Kd {layout.TEXTURE_FILE}" not in mtl:
        c.add("texture", scan.path(layout.MTL_FILE), f"does not name its texture (map_Kd {layout.TEXTURE_FILE})",
              "re-download this scan's files")
    try:
        decode_color(scan.path(layout.TEXTURE_FILE).read_bytes())
    except ValueError as err:
        c.add("texture", scan.path(layout.TEXTURE_FILE), f"is not a readable image ({err})",
              "re-download this scan's files")


def _check_sequence(scan: RScanScan, c: Collector, quick: bool, on_frame) -> None:
    if scan.path(layout.SEQUENCE_ZIP).is_file() and scan.path(layout.SEQUENCE_DIR).is_dir():
        scan.sequence_path  # raises when the two differ  # noqa: B018
        c.warn("sequence", scan.path(layout.SEQUENCE_DIR), f"and {layout.SEQUENCE_ZIP} both exist (same files); "
               "the zip is read", "remove one")
    seq = scan.sequence
    info = scan.info()
    where = seq.path
    stray = scan.stray_frames()
    if stray:
        c.add("frame-count", where, f"holds files of {len(stray)} frame(s) at or beyond m_frames.size = "
              f"{info.num_frames} (e.g. frame-{stray[0]:06d}): no stage reads them", "remove them or fix m_frames.size")
    indices = [i for i, kinds in scan.frame_files().items() if "pose.txt" in kinds and i < info.num_frames]
    if not indices:
        c.add("frames", where, "has no frames", "re-download sequence.zip")
        return
    gaps = sorted(set(range(indices[-1] + 1)) - set(indices))
    if gaps:
        c.add("frame-gap", where, f"frames are not contiguous: missing frame(s) {frames_text(gaps)}",
              "re-download sequence.zip; tools stop at the first missing frame")
    if info.num_frames != len(indices):
        c.add("info", where / layout.INFO_FILE, f"m_frames.size = {info.num_frames} but there are {len(indices)} frames",
              "fix m_frames.size or restore the missing frames")
    incomplete = [i for i in indices if not {f"frame-{i:06d}.color.jpg", f"frame-{i:06d}.depth.pgm"} <= seq.names]
    if incomplete:
        c.add("frames", where, f"frame(s) {frames_text(incomplete)} lack a colour or depth image",
              "re-download sequence.zip")
    expected = info.color_camera.scaled(info.depth_camera.width, info.depth_camera.height)
    if np.abs(expected.K - info.depth_camera.K).max() > 1.0:
        c.add("info", where / layout.INFO_FILE, "depth intrinsics are not the colour intrinsics scaled to the depth size",
              "check m_calibrationDepthIntrinsic")
    c.report.frames += check_frames(scan, c, quick, on_frame)


def _check_rscan_annotation(scan: RScanScan, predicates: list[str], c: Collector) -> None:
    mesh = scan.mesh()
    ply_path = scan.path(layout.LABELS_FILE)
    if scan.path(layout.OBJ_FILE).is_file():
        obj = c.run("mesh", scan.obj_mesh)
        if obj is not None:
            v, f = obj
            if len(v) != len(mesh.points) or len(f) != len(mesh.faces):
                c.add("vertex-count", scan.path(layout.OBJ_FILE), f"has {len(v)} vertices / {len(f)} faces, the labels "
                      f"PLY has {len(mesh.points)} / {len(mesh.faces)}", "use the v2 files of both (same geometry)")
            elif np.abs(v - mesh.points).max() > 1e-4 or (f != mesh.faces).any():
                c.add("geometry", scan.path(layout.OBJ_FILE), "vertices or faces differ from the labels PLY",
                      "use the v2 files of both (same geometry)")
    segments = c.run("segments", scan.segments)
    if segments is not None and len(segments) != len(mesh.points):
        c.add("segments", scan.path(layout.SEGS_FILE), f"has {len(segments)} segIndices for {len(mesh.points)} vertices",
              "re-download the segs file of the v2 release")
        segments = None
    objects = c.run("objects", scan.objects)
    if objects is None:
        return
    ids = np.unique(mesh.instance)
    ids = ids[ids > 0]
    absent = sorted(set(objects) - set(ids.tolist()))
    if absent:
        c.warn("objects", scan.dataset.root / layout.OBJECTS_FILE, f"scan {scan.scan_id}: object(s) {absent} have no "
               "vertex in the labels PLY", "their correspondences say 'absent'; re-download if unexpected")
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
                c.add("labels", scan.dataset.root / layout.OBJECTS_FILE, f"scan {scan.scan_id} object {oid} "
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
    rel_file = scan.dataset.root / layout.RELATIONSHIPS_FILE
    for rel in scan.relationships():
        missing = [i for i in (rel.subject, rel.object) if i not in objects]
        if missing:
            c.add("relationship", rel_file, f"scan {scan.scan_id}: relationship {[rel.subject, rel.object, rel.predicate]}"
                  f" names unknown object(s) {missing}", "drop it or fix the ids")
        if predicates and (rel.predicate >= len(predicates) or predicates[rel.predicate] != rel.name):
            c.add("predicate", rel_file, f"scan {scan.scan_id}: predicate id {rel.predicate} is not line "
                  f"{rel.predicate} ('{rel.name}') of relationships.txt", "use the relationships.txt of the release")


def _check_colors(scan: RScanScan, mesh, objects, ids, c: Collector) -> None:
    ply_path = scan.path(layout.LABELS_FILE)
    seen: dict[str, int] = {}
    for oid, o in sorted(objects.items()):
        if o.ply_color in seen:
            c.add("color", scan.dataset.root / layout.OBJECTS_FILE, f"scan {scan.scan_id}: objects {seen[o.ply_color]} "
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


def _check_groups(scan: RScanScan, mesh, segments, groups, c: Collector) -> None:
    path = scan.path(layout.SEMSEG_FILE)
    c.run("semseg", scan.object_boxes)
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
