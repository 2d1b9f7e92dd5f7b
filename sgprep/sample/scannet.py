"""Write a synthetic ScanNet v2 dataset in the exact release layout (docs/conventions.md)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np

from sgprep.datasets.scannet import LABEL_MAP_FILE
from sgprep.geometry.camera import Camera
from sgprep.geometry.transforms import invert_rigid
from sgprep.io.files import output_folder, write_bytes_atomic, write_text_atomic
from sgprep.io.images import encode_jpeg, encode_png
from sgprep.io.ply import write_ply
from sgprep.io.sens import SensHeader, write_sens
from sgprep.sample.catalog import CLASSES
from sgprep.sample.common import SEGS_PARAMS, held_out_rooms, random_frame, scan_points, write_json
from sgprep.sample.render import Renderer
from sgprep.sample.room import build_mesh, camera_path, make_rescan, make_room

#: ScanNet's usual colour calibration; depth K = colour K scaled to 640×480 about pixel centres.
COLOR_K = np.array([[1170.187988, 0, 647.75], [0, 1170.187988, 483.75], [0, 0, 1.0]])
COLOR_SIZE, DEPTH_SIZE = (1296, 968), (640, 480)
TSV_COLUMNS = ["id", "raw_category", "category", "count", "nyu40id", "eigen13id", "nyuClass", "nyu40class",
               "eigen13class", "ModelNet40", "ModelNet10", "ShapeNetCore55", "synsetoffset", "wnsynsetid",
               "wnsynsetkey", "mpcat40", "mpcat40index"]


def nyu40_color(label: int) -> tuple[int, int, int]:
    """Deterministic display colour of an NYU40 class (labels.ply colours)."""
    rng = np.random.default_rng(label)
    return (0, 0, 0) if label == 0 else tuple(int(c) for c in rng.integers(40, 256, 3))


def _mat(m: np.ndarray) -> str:
    return " ".join(f"{x:.6f}" for x in np.asarray(m).reshape(-1))


def _write_scan(folder: Path, scan_id: str, room, to_scan: np.ndarray, frames: int, rng, detail: float,
                invalid_pose: bool, export: bool, on_frame) -> None:
    """Write one scan folder (made by :func:`~sgprep.io.files.output_folder`)."""
    mesh = build_mesh(room, detail, rng)
    points = scan_points(mesh, to_scan).astype(np.float32)
    _write_annotated_mesh(folder, scan_id, room, mesh, points, rng)
    color = Camera(COLOR_K, *COLOR_SIZE)
    depth = color.scaled(*DEPTH_SIZE)
    poses = np.array([to_scan @ p for p in camera_path(room, frames, rng)])
    stored = [np.full((4, 4), -np.inf) if invalid_pose and i == frames // 2 else pose for i, pose in enumerate(poses)]
    renderer = Renderer(replace(mesh, vertices=points.astype(np.float64)))
    images = _write_sens(folder / f"{scan_id}.sens", renderer, color, depth, poses, stored, export, on_frame)
    meta = {"axisAlignment": _mat(invert_rigid(to_scan)), "colorHeight": COLOR_SIZE[1], "colorToDepthExtrinsics":
            _mat(np.eye(4)), "colorWidth": COLOR_SIZE[0], "depthHeight": DEPTH_SIZE[1], "depthWidth": DEPTH_SIZE[0],
            "fx_color": f"{color.fx:.6f}", "fx_depth": f"{depth.fx:.6f}", "fy_color": f"{color.fy:.6f}",
            "fy_depth": f"{depth.fy:.6f}", "mx_color": f"{color.cx:.6f}", "mx_depth": f"{depth.cx:.6f}",
            "my_color": f"{color.cy:.6f}", "my_depth": f"{depth.cy:.6f}", "numColorFrames": frames,
            "numDepthFrames": frames, "numIMUmeasurements": 0, "sceneType": room.kind.title()}
    write_text_atomic(folder / f"{scan_id}.txt", "".join(f"{k} = {v}\n" for k, v in meta.items()))
    if export:
        _write_export(folder, images, stored, color, depth)


def _write_annotated_mesh(folder: Path, scan_id: str, room, mesh, points: np.ndarray, rng) -> None:
    """``_vh_clean_2.ply``, its ``labels.ply``, the segs file and the aggregation."""
    # ScanNet instance ids differ between scans of a room: number the objects in a fresh random order.
    objs = [o for o in room.objects if o.id]
    order = rng.permutation(len(objs))
    agg_id = {objs[k].id: n for n, k in enumerate(order)}
    nyu = np.array([CLASSES[o.label].nyu40 if o.id else 0 for o in room.objects])
    nyu_of = dict(zip([o.id for o in room.objects], nyu))
    vert_nyu = np.array([nyu_of[i] for i in mesh.instance], np.uint16)
    xyz = [("x", points[:, 0]), ("y", points[:, 1]), ("z", points[:, 2])]
    alpha = np.full(len(points), 255, np.uint8)
    write_ply(folder / f"{scan_id}_vh_clean_2.ply", xyz + [("red", mesh.rgb[:, 0]), ("green", mesh.rgb[:, 1]),
                                                          ("blue", mesh.rgb[:, 2]), ("alpha", alpha)],
              mesh.faces, binary=True)
    lab_rgb = np.array([nyu40_color(int(n)) for n in range(41)], np.uint8)[vert_nyu]
    write_ply(folder / f"{scan_id}_vh_clean_2.labels.ply", xyz + [("red", lab_rgb[:, 0]), ("green", lab_rgb[:, 1]),
                                                                 ("blue", lab_rgb[:, 2]), ("alpha", alpha),
                                                                 ("label", vert_nyu)], mesh.faces, binary=True)
    segs_name = f"{scan_id}_vh_clean_2.0.010000.segs.json"
    write_json(folder / segs_name, {"params": SEGS_PARAMS,
                                    "sceneId": scan_id, "segIndices": mesh.segment.tolist()})
    groups = [{"id": agg_id[o.id], "objectId": agg_id[o.id], "segments": sorted(set(mesh.segment[mesh.instance == o.id]
                                                                                      .tolist())), "label": o.label}
              for o in sorted(objs, key=lambda o: agg_id[o.id])]
    write_json(folder / f"{scan_id}.aggregation.json", {"sceneId": f"scannet.{scan_id}", "appId": "sgprep.sample",
                                                       "segGroups": groups, "segmentsFile": f"scannet.{segs_name}"})


def _homogeneous(camera: Camera) -> np.ndarray:
    """The (4, 4) intrinsics ScanNet stores."""
    k = np.eye(4)
    k[:3, :3] = camera.K
    return k


def _write_sens(path: Path, renderer: Renderer, color: Camera, depth: Camera, poses, stored, keep: bool,
                on_frame) -> list[tuple[bytes, np.ndarray]]:
    """Render every frame into the ``.sens`` file; returns the (JPEG, depth) images when ``keep``."""
    images = []

    def stream():
        for pose, pose_on_disk in zip(poses, stored):
            jpeg, d = encode_jpeg(renderer.color(color, pose)), renderer.depth(depth, pose)
            if keep:
                images.append((jpeg, d))
            if on_frame:
                on_frame()
            yield pose_on_disk, jpeg, d

    header = SensHeader("StructureSensor", _homogeneous(color), np.eye(4), _homogeneous(depth), np.eye(4), 2, 1,
                        *COLOR_SIZE, *DEPTH_SIZE, 1000.0, len(poses))
    write_sens(path, header, stream())
    return images


def _write_export(folder: Path, images, stored, color: Camera, depth: Camera) -> None:
    """What ScanNet's SensReader writes with --export_color/depth/poses/intrinsics."""
    sub = {name: output_folder(folder, folder / name) for name in ("color", "depth", "pose", "intrinsic")}
    for i, ((jpeg, d), pose) in enumerate(zip(images, stored)):
        write_bytes_atomic(sub["color"] / f"{i}.jpg", jpeg)
        write_bytes_atomic(sub["depth"] / f"{i}.png", encode_png(d))
        write_text_atomic(sub["pose"] / f"{i}.txt", _matrix_text(pose))
    for name, m in (("intrinsic_color", _homogeneous(color)), ("extrinsic_color", np.eye(4)),
                    ("intrinsic_depth", _homogeneous(depth)), ("extrinsic_depth", np.eye(4))):
        write_text_atomic(sub["intrinsic"] / f"{name}.txt", _matrix_text(m))


def _matrix_text(m: np.ndarray) -> str:
    """A matrix as ``np.savetxt(fmt="%f")`` writes it, as SensReader's export does."""
    return "".join(" ".join(f"{x:f}" for x in row) + "\n" for row in np.asarray(m))


def write_scannet(out: str | Path, rooms: int = 2, rescans: int = 1, frames: int = 12, seed: int = 0,
                  detail: float = 4.0, invalid_pose: bool = False, export: bool = False,
                  on_frame: Callable[[], None] | None = None, validation: int | None = None) -> list[str]:
    """Generate a ScanNet-layout dataset under ``out``; returns the scan ids written.

    Args:
        rooms: rooms ``scene0000``…; every third room from the second on (or the last ``validation``
            rooms when that is given) goes to ``scannetv2_val.txt``.
        rescans: extra scans per room (``_01``…), with objects moved and a new coordinate frame.
        frames: frames per scan, inside ``.sens`` (1296×968 JPEG colour, 640×480 zlib depth).
        seed: same seed → byte-identical files.
        invalid_pose: write one all ``-inf`` pose per scan, as some real ScanNet scans have.
        export: also write SensReader's ``color/ depth/ pose/ intrinsic/`` export next to the ``.sens``.
    """
    out = output_folder(out)
    rng = np.random.default_rng(seed)
    written, splits = [], {"train": [], "val": []}
    held_out = held_out_rooms(rooms, validation)
    for r in range(rooms):
        room = make_room(rng)
        versions = [room] + [make_rescan(room, rng)[0] for _ in range(rescans)]
        for k, version in enumerate(versions):
            scan_id = f"scene{r:04d}_{k:02d}"
            _write_scan(output_folder(out, out / "scans" / scan_id), scan_id, version, random_frame(rng), frames, rng, detail,
                        invalid_pose, export, on_frame)
            written.append(scan_id)
            splits["val" if r in held_out else "train"].append(scan_id)
    for name, ids in splits.items():
        write_text_atomic(out / f"scannetv2_{name}.txt", "".join(f"{s}\n" for s in ids))
    rows = ["\t".join(TSV_COLUMNS)]
    for k, c in enumerate(CLASSES.values(), 1):
        rows.append("\t".join(str(x) for x in [k, c.label, c.label, 100, c.nyu40, c.eigen13, c.label, c.label,
                                                 c.label, "", "", "", "", "", "", c.label, c.nyu40]))
    write_text_atomic(out / LABEL_MAP_FILE, "\n".join(rows) + "\n")
    return written
