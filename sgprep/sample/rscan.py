"""Write a synthetic 3RScan v2 + 3DSSG dataset in the exact release layout (docs/conventions.md)."""

from __future__ import annotations

import uuid
import zipfile
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np

import sgprep.datasets.rscan as layout
from sgprep.datasets.base import PREDICATES
from sgprep.geometry.camera import RAW_TO_UPRIGHT, Camera
from sgprep.geometry.transforms import invert_rigid, to_column_major
from sgprep.io.files import output_folder, replacing, write_bytes_atomic, write_text_atomic
from sgprep.io.images import encode_jpeg, encode_pgm16, encode_png
from sgprep.io.obj import write_obj
from sgprep.io.ply import write_ply
from sgprep.sample.catalog import CLASSES
from sgprep.sample.common import (SEGS_PARAMS, held_out_rooms, instance_color, obb, object_axes, random_frame, rounded,
                                  scan_points, write_json)
from sgprep.sample.render import Renderer
from sgprep.sample.room import RescanChanges, Room, attributes, build_mesh, camera_path, make_rescan, make_room, \
    relationships

#: Real 3RScan colour calibrations (two devices); depth K is derived by scaling about pixel centres.
INTRINSICS = [(877.5, 877.5, 479.75, 269.75), (756.832, 756.026, 492.889, 270.419)]
COLOR_SIZE, DEPTH_SIZE = (960, 540), (224, 172)
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # fixed member timestamps: byte-identical reruns


def _scan_id(rng: np.random.Generator) -> str:
    return str(uuid.UUID(bytes=rng.bytes(16)))


def _num(x: float) -> str:
    return f"{x:.6g}"


def _matrix_text(m: np.ndarray) -> str:
    return " ".join(_num(x) for x in np.asarray(m).reshape(-1))


def info_text(color: Camera, depth: Camera, frames: int) -> str:
    """``_info.txt`` with the real key names, single spaces and no trailing blank line."""
    k4 = np.eye(4)
    k4[:3, :3] = color.K
    d4 = np.eye(4)
    d4[:3, :3] = depth.K
    lines = [("m_versionNumber", "4"), ("m_sensorName", "tangoDevice (calibrated)"),
             ("m_colorWidth", str(color.width)), ("m_colorHeight", str(color.height)),
             ("m_depthWidth", str(depth.width)), ("m_depthHeight", str(depth.height)), ("m_depthShift", "1000"),
             ("m_calibrationColorIntrinsic", _matrix_text(k4)), ("m_calibrationColorExtrinsic", _matrix_text(np.eye(4))),
             ("m_calibrationDepthIntrinsic", _matrix_text(d4)), ("m_calibrationDepthExtrinsic", _matrix_text(np.eye(4))),
             ("m_frames.size", str(frames))]
    return "\n".join(f"{k} = {v}" for k, v in lines)


def _zip_write(zf: zipfile.ZipFile, name: str, data: bytes) -> None:
    info = zipfile.ZipInfo(name, date_time=_ZIP_DATE)
    info.compress_type = zipfile.ZIP_DEFLATED
    info.external_attr = 0o644 << 16
    info.create_system = 3
    zf.writestr(info, data, compresslevel=6)


def _write_scan(folder: Path, scan_id: str, room: Room, to_scan: np.ndarray, frames: int, rng, detail: float,
                on_frame: Callable[[], None] | None) -> tuple[list[dict], list]:
    """Write one scan folder (made by :func:`~sgprep.io.files.output_folder`); returns its
    objects.json records and relationships."""
    mesh = build_mesh(room, detail, rng)
    points = scan_points(mesh, to_scan)
    records = {o.id: o for o in room.objects if o.id}
    ids = mesh.instance.astype(np.uint16)
    table = {oid: CLASSES[o.label] for oid, o in records.items()}

    def per_vertex(attr: str, dtype) -> np.ndarray:
        lut = np.array([getattr(table[i], attr) if i in table else 0 for i in range(ids.max() + 1)], dtype)
        return lut[ids]

    colors = np.array([instance_color(i) if i else (0, 0, 0) for i in range(ids.max() + 1)], np.uint8)[ids]
    write_ply(folder / layout.LABELS_FILE, [
        ("x", points[:, 0].astype(np.float32)), ("y", points[:, 1].astype(np.float32)),
        ("z", points[:, 2].astype(np.float32)), ("red", colors[:, 0]), ("green", colors[:, 1]),
        ("blue", colors[:, 2]), ("objectId", ids), ("globalId", per_vertex("global_id", np.uint16)),
        ("NYU40", per_vertex("nyu40", np.uint8)), ("Eigen13", per_vertex("eigen13", np.uint8)),
        ("RIO27", per_vertex("rio27", np.uint8))], mesh.faces)
    # Texture atlas: one 16-px tile per instance, filled with its appearance colour.
    order = {oid: k for k, oid in enumerate(sorted({0, *records}))}
    tiles = int(np.ceil(np.sqrt(len(order))))
    atlas = np.zeros((16 * tiles, 16 * tiles, 3), np.uint8)
    tile_of = np.array([order[i] for i in mesh.instance])
    for oid, k in order.items():
        atlas[16 * (k // tiles):16 * (k // tiles + 1), 16 * (k % tiles):16 * (k % tiles + 1)] = \
            mesh.rgb[mesh.instance == oid][0]
    uv = np.stack([(tile_of % tiles + 0.5) / tiles, 1 - (tile_of // tiles + 0.5) / tiles], 1)
    write_obj(folder / layout.OBJ_FILE, points, mesh.faces, uv, layout.MTL_FILE)
    write_text_atomic(folder / layout.MTL_FILE,
                      f"newmtl material_0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nmap_Kd {layout.TEXTURE_FILE}\n")
    write_bytes_atomic(folder / layout.TEXTURE_FILE, encode_png(atlas))
    write_json(folder / layout.SEGS_FILE, {"params": SEGS_PARAMS,
                                        "sceneId": scan_id, "segIndices": mesh.segment.tolist()})
    groups = []
    for k, (oid, o) in enumerate(sorted(records.items())):
        sel = mesh.instance == oid
        axes = object_axes(room, oid, to_scan[:3, :3])
        normal = axes[2] if o.placement != "wall" else axes[1]
        groups.append({"id": oid, "objectId": oid, "partId": oid, "index": k, "label": o.label,
                       "dominantNormal": rounded(normal), "segments": sorted(set(mesh.segment[sel].tolist())),
                       "obb": obb(points[sel], axes)})
    write_json(folder / layout.SEMSEG_FILE, {"scan_id": scan_id, "sceneId": f"3RScan.{scan_id}", "appId": "sgprep.sample",
                                          "segGroups": groups, "segmentsFile": f"3RScan.{scan_id}.segs.v2.json"})
    _write_sequence(folder / layout.SEQUENCE_ZIP, Renderer(replace(mesh, vertices=points)), room, to_scan, frames, rng, on_frame)
    objects = [{"id": str(oid), "global_id": str(table[oid].global_id), "label": o.label,
                "ply_color": "#{:02x}{:02x}{:02x}".format(*instance_color(oid)), "nyu40": str(table[oid].nyu40),
                "eigen13": str(table[oid].eigen13), "rio27": str(table[oid].rio27),
                "affordances": list(table[oid].affordances), "attributes": attributes(o)}
               for oid, o in sorted(records.items())]
    return objects, [list(r) for r in relationships(room)]


def _write_sequence(path: Path, renderer: Renderer, room: Room, to_scan: np.ndarray, frames: int, rng,
                    on_frame) -> None:
    fx, fy, cx, cy = INTRINSICS[int(rng.integers(len(INTRINSICS)))]
    color = Camera(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), *COLOR_SIZE)
    depth = color.scaled(*DEPTH_SIZE)
    # The device is held portrait: the raw camera is the upright one turned 90°, so rotating the
    # stored image clockwise gives the upright view (pose_up = pose_raw @ RAW_TO_UPRIGHT).
    raw_poses = [to_scan @ p @ invert_rigid(RAW_TO_UPRIGHT) for p in camera_path(room, frames, rng)]
    with replacing(path) as fh, zipfile.ZipFile(fh, "w") as zf:
        _zip_write(zf, layout.INFO_FILE, info_text(color, depth, frames).encode("ascii"))
        for i, pose in enumerate(raw_poses):
            _zip_write(zf, f"frame-{i:06d}.color.jpg", encode_jpeg(renderer.color(color, pose)))
            _zip_write(zf, f"frame-{i:06d}.depth.pgm", encode_pgm16(renderer.depth(depth, pose)))
            _zip_write(zf, f"frame-{i:06d}.pose.txt",
                       ("\n".join(" ".join(f"{x:.6f}" for x in row) for row in pose) + "\n").encode("ascii"))
            if on_frame:
                on_frame()


def write_rscan(out: str | Path, rooms: int = 2, rescans: int = 2, frames: int = 12, seed: int = 0,
                detail: float = 4.0, on_frame: Callable[[], None] | None = None, extra_boxes: int = 0,
                validation: int | None = None) -> list[str]:
    """Generate a 3RScan-layout dataset under ``out``; returns the scan ids written.

    Args:
        rooms: reference scans (one per room); every third room from the second on is ``validation``,
            or the last ``validation`` rooms when that is given.
        rescans: rescans per room, each with moved, removed, deformed and new objects.
        frames: frames per scan (960×540 colour, 224×172 depth, as the real sensor).
        seed: same seed → byte-identical files.
        detail: mesh grid cells per metre (triangle count grows with its square).
        extra_boxes: boxes added to every room's floor (for stress tests and benchmarks).
    """
    out = output_folder(out)
    rng = np.random.default_rng(seed)
    meta, objects, rels, written = [], [], [], []
    held_out = held_out_rooms(rooms, validation)
    for r in range(rooms):
        room = make_room(rng, extra_boxes=extra_boxes)
        ref_id = _scan_id(rng)
        scene = {"reference": ref_id, "type": "validation" if r in held_out else "train", "ambiguity": [], "scans": []}
        versions: list[tuple[str, Room, np.ndarray, RescanChanges | None]] = [(ref_id, room, np.eye(4), None)]
        for _ in range(rescans):
            later, changes = make_rescan(room, rng)
            to_ref = random_frame(rng)
            versions.append((_scan_id(rng), later, to_ref, changes))
        for scan_id, version, to_ref, changes in versions:
            objs, rel = _write_scan(output_folder(out, out / scan_id), scan_id, version, invert_rigid(to_ref), frames,
                                    rng, detail, on_frame)
            objects.append({"scan": scan_id, "objects": objs})
            rels.append({"scan": scan_id, "relationships": rel, "objects": {o["id"]: o["label"] for o in objs}})
            written.append(scan_id)
            if changes is not None:
                scene["scans"].append({
                    "reference": scan_id, "transform": rounded(to_column_major(to_ref)),
                    "nonrigid": changes.nonrigid, "removed": changes.removed,
                    # 3RScan (rio_lib) reads a rigid matrix as: reference-frame points → the moved
                    # object in the rescan's own frame; the room frame is the reference's here
                    "rigid": [{"instance_reference": i, "instance_rescan": i, "symmetry": 0,
                               "transform": rounded(to_column_major(invert_rigid(to_ref) @ t))}
                              for i, t in sorted(changes.rigid.items())]})
        meta.append(scene)
    write_json(out / layout.META_FILE, meta)
    write_json(out / layout.OBJECTS_FILE, {"scans": objects})
    write_json(out / layout.RELATIONSHIPS_FILE, {"scans": rels})
    write_text_atomic(out / layout.PREDICATES_FILE, "\n".join(PREDICATES) + "\n")
    write_text_atomic(out / "classes.txt", "".join(f"{c.global_id}\t{c.label}\t{c.label} (synthetic sample class)\t"
                                                   f"{c.material}\n" for c in CLASSES.values()))
    write_text_atomic(
        out / layout.MAPPING_FILE,
        "Global ID,Label,NYU40 ID,NYU40 Mapping,Eigen13 ID,Eigen13 Mapping,RIO27 ID,RIO27 Mapping,RIO7 ID,"
        "RIO7 Mapping,#sum,#train,#test,#val\n"
        + "".join(f"{c.global_id},{c.label},{c.nyu40},{c.label},{c.eigen13},{c.label},{c.rio27},{c.label},0,-,0,0,0,0\n"
                  for c in sorted(CLASSES.values(), key=lambda c: c.global_id)))
    return written
