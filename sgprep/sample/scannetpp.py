"""Write a synthetic ScanNet++ dataset in the exact release layout (docs/datasets.md, ScanNet++).

Across its scenes it holds both colour forms (extracted ``rgb/frame_%06d.jpg`` in even scenes,
``rgb.mkv`` in odd ones) and both ``depth.bin`` encodings (a DEFLATE stream of float32 metres in
even scenes, LZ4 records of uint16 mm in odd ones), the JSON poses, COLMAP text registering all
frames but one, an anonymisation mask and one pair of overlapping segGroups per scene. The video
holds one frame more than the JSON lists, as real captures do (scannetpp#104). Each scene's ``dslr/``
holds fisheye stills raycast through the Kannala–Brandt model, their anonymisation masks, COLMAP
text (one ``OPENCV_FISHEYE`` camera), ``train_test_lists.json`` and a nerfstudio
``transforms.json`` in nerfstudio's own frame (the toolbox's conversion), which no stage reads.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from sgprep.datasets.scannetpp import ANNOTATION_FILE, BENCHMARK, MASK_FILE, MESH_FILE, POSES_FILE, SEGMENTS_FILE
from sgprep.errors import DataError
from sgprep.geometry.camera import Camera
from sgprep.geometry.fisheye import Fisheye
from sgprep.io.colmap import matrix_quaternion
from sgprep.io.images import encode_jpeg, encode_png
from sgprep.io.iphone import DEPTH_HEIGHT, DEPTH_WIDTH, write_depth_bin, write_video
from sgprep.io.ply import write_ply
from sgprep.sample.catalog import CLASSES
from sgprep.sample.common import held_out_rooms, obb, object_axes, rounded, write_json
from sgprep.sample.render import Renderer
from sgprep.sample.room import STRUCTURE, build_mesh, camera_path, make_room

#: An iPhone-like colour calibration (pixel centres at integers); COLMAP stores cx, cy + 0.5.
COLOR_K = np.array([[1445.25, 0, 958.75], [0, 1445.25, 721.5], [0, 0, 1.0]])
COLOR_SIZE = (1920, 1440)
#: A fisheye DSLR at ScanNet++'s resized size: its corners 81° off the axis (pixel centres at integers)
DSLR_CAMERA = Fisheye(np.array([[780.0, 0, 875.5], [0, 780.0, 583.5], [0, 0, 1.0]]), 1752, 1168,
                      (-0.03, 0.004, -0.001, 0.0002))
#: raw label → ``semantic_map_to`` of map_benchmark.csv: a rename, a drop ("None"); the rest keep their name
BENCHMARK_MAP = {"pillow": "cushion", "box": "None"}
#: what ScanNet++'s segments.json ``params`` holds
SEGMENT_PARAMS = {"kThresh": 0.01, "segMinVerts": 20}


def _write_metadata(out: Path) -> None:
    labels = list(CLASSES)
    (out / BENCHMARK).mkdir(parents=True, exist_ok=True)
    (out / "metadata" / "semantic_classes.txt").write_text("".join(f"{c}\n" for c in labels))
    (out / "metadata" / "instance_classes.txt").write_text("".join(f"{c}\n" for c in labels if c not in STRUCTURE))
    benchmark = [BENCHMARK_MAP.get(c, c) for c in labels if BENCHMARK_MAP.get(c) != "None"]
    (out / BENCHMARK / "top100.txt").write_text("".join(f"{c}\n" for c in benchmark))
    (out / BENCHMARK / "top100_instance.txt").write_text("".join(f"{c}\n" for c in benchmark if c not in STRUCTURE))
    rows = ["class,count,semantic_map_to,instance_map_to"]
    rows += [f"{c},{100 + k},{BENCHMARK_MAP.get(c, '')},{BENCHMARK_MAP.get(c, '') if c not in STRUCTURE else 'None'}"
             for k, c in enumerate(labels)]
    (out / BENCHMARK / "map_benchmark.csv").write_text("\n".join(rows) + "\n")


def _overlapping_pair(room) -> tuple[int, int] | None:
    """(parent, child) ids of an object standing on another: the parent's group also lists the child's
    vertices, as ScanNet++ groups overlap (≤ 3 labels a vertex)."""
    for obj in room.objects:
        if obj.placement.startswith("on:"):
            return int(obj.placement[3:]), obj.id
    return None


def _write_scans(folder: Path, scene: str, room, mesh, rng) -> int:
    """``scans/``: the mesh, identity ``segments.json``, ``segments_anno.json`` and the mask; returns the
    anonymised object's id."""
    folder.mkdir(parents=True, exist_ok=True)
    p = mesh.vertices.astype(np.float32)
    write_ply(folder / MESH_FILE, [("x", p[:, 0]), ("y", p[:, 1]), ("z", p[:, 2]), ("red", mesh.rgb[:, 0]),
                                   ("green", mesh.rgb[:, 1]), ("blue", mesh.rgb[:, 2])], mesh.faces, binary=True)
    n = len(p)
    write_json(folder / SEGMENTS_FILE, {"params": SEGMENT_PARAMS, "sceneId": scene, "segIndices": list(range(n))})
    pair = _overlapping_pair(room)
    groups = []
    for obj in room.objects:
        if not obj.id:
            continue
        members = mesh.instance == obj.id
        if pair and obj.id == pair[0]:
            members |= mesh.instance == pair[1]
        axes = object_axes(room, obj.id, np.eye(3))
        groups.append({"id": obj.id, "objectId": obj.id, "label": obj.label,
                       "segments": np.flatnonzero(members).tolist(), "obb": obb(mesh.vertices[members], axes)})
    if pair:  # the larger group last: a last-wins reading would give it the child's vertices
        groups.sort(key=lambda g: g["objectId"] == pair[0])
    write_json(folder / ANNOTATION_FILE, {"sceneId": f"scannetpp.{scene}", "appId": "stk.v1", "annId": 1,
                                          "segGroups": groups})
    # anonymised: a picture (one could show a face), else the door
    target = next((o.id for o in room.objects if o.label == "picture"), None) or \
        next(o.id for o in room.objects if o.label == "door")
    (folder / MASK_FILE).write_text("".join(f"{i}\n" for i in np.flatnonzero(mesh.instance == target)))
    return target


def _colmap_text(folder: Path, poses: list[np.ndarray], names: list[str], model: str, k: np.ndarray,
                 size: tuple[int, int], distortion) -> None:
    """``colmap/{cameras,images,points3D}.txt``: one camera of ``model`` (COLMAP's half-pixel centres),
    the w2c poses of the images ``names``."""
    folder.mkdir(parents=True, exist_ok=True)
    params = " ".join(f"{v:.6f}" for v in (k[0, 0], k[1, 1], k[0, 2] + 0.5, k[1, 2] + 0.5)) + \
        "".join(f" {v:g}" for v in distortion)
    (folder / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        f"# Number of cameras: 1\n1 {model} {size[0]} {size[1]} {params}\n")
    lines = ["# Image list with two lines of data per image:", "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)", f"# Number of images: {len(names)}, mean observations per "
             "image: 0"]
    for image_id, (pose, name) in enumerate(zip(poses, names), 1):
        w2c = np.linalg.inv(pose)
        q, t = matrix_quaternion(w2c[:3, :3]), w2c[:3, 3]
        lines += [f"{image_id} " + " ".join(f"{v:.9f}" for v in (*q, *t)) + f" 1 {name}", ""]
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    (folder / "points3D.txt").write_text("# 3D point list with one line of data per point:\n# Number of points: 0\n")


def _write_iphone(folder: Path, scene_index: int, renderer: Renderer, poses: np.ndarray, rng, on_frame) -> None:
    """``iphone/``: colour (extracted or video), ``depth.bin``, the JSON poses and COLMAP text."""
    folder.mkdir(parents=True, exist_ok=True)
    color = Camera(COLOR_K, *COLOR_SIZE)
    depth_cam = color.scaled(DEPTH_WIDTH, DEPTH_HEIGHT)
    extracted = scene_index % 2 == 0

    def colours():
        for i, pose in enumerate(poses):
            rgb = renderer.color(color, pose)
            if extracted:
                (folder / "rgb").mkdir(exist_ok=True)
                (folder / "rgb" / f"frame_{i:06d}.jpg").write_bytes(encode_jpeg(rgb))
            if on_frame:
                on_frame()
            yield rgb

    if extracted:
        for _ in colours():
            pass
    else:
        write_video(folder / "rgb.mkv", colours(), *COLOR_SIZE)
    write_depth_bin(folder / "depth.bin", [renderer.depth(depth_cam, p) for p in poses], 1 if extracted else 2)
    listed = len(poses) - 1  # the video holds one frame past the JSON
    entries = {}
    for i in range(listed):
        aligned = poses[i].copy()
        aligned[:3, 3] += rng.normal(0, 0.002, 3)  # ARKit's pose sits slightly off the mesh (scannetpp#111)
        entries[f"frame_{i:06d}"] = {"timestamp": round(i / 60, 6), "intrinsic": [rounded(r) for r in COLOR_K],
                                     "pose": [rounded(r) for r in aligned @ np.diag([1.0, -1.0, -1.0, 1.0])],
                                     "aligned_pose": [rounded(r) for r in aligned]}
    write_json(folder / POSES_FILE, entries)
    registered = [i for i in range(listed) if i != 1 or listed < 3]
    _colmap_text(folder / "colmap", [poses[i] for i in registered], [f"frame_{i:06d}.jpg" for i in registered],
                 "OPENCV", color.K, COLOR_SIZE, (0, 0, 0, 0))


def _nerfstudio_pose(pose: np.ndarray) -> list:
    """A mesh-frame OpenCV camera-to-world as the toolbox writes it to ``transforms.json``: OpenGL axes
    and permuted world axes (``c2w[:3, 1:3] *= -1; c2w = c2w[[1, 0, 2, 3]]; c2w[2] *= -1``)."""
    c2w = pose.copy()
    c2w[:3, 1:3] *= -1
    c2w = c2w[[1, 0, 2, 3]]
    c2w[2] *= -1
    return [rounded(row) for row in c2w]


def _write_dslr(folder: Path, renderer: Renderer, poses: np.ndarray, first: int, anonymised: int) -> None:
    """``dslr/``: fisheye ``resized_images/DSC#####.JPG`` and their anonymisation masks (255 valid,
    0 where the anonymised object shows), COLMAP text, ``train_test_lists.json`` (the last image
    held out for novel views) and nerfstudio's ``transforms.json``."""
    cam, names = DSLR_CAMERA, [f"DSC{first + i:05d}.JPG" for i in range(len(poses))]
    (folder / "resized_images").mkdir(parents=True, exist_ok=True)
    (folder / "resized_anon_masks").mkdir(exist_ok=True)
    for name, pose in zip(names, poses):
        rgb, ids = renderer.color_and_instances(cam, pose)
        (folder / "resized_images" / name).write_bytes(encode_jpeg(rgb))
        (folder / "resized_anon_masks" / f"{Path(name).stem}.png").write_bytes(
            encode_png(np.where(ids == anonymised, 0, 255).astype(np.uint8)))
    _colmap_text(folder / "colmap", list(poses), names, "OPENCV_FISHEYE", cam.K, (cam.width, cam.height), cam.k)
    lists = {"train": names[:-1] or names, "test": names[-1:] if len(names) > 1 else []}
    write_json(folder / "train_test_lists.json", lists)
    frames = {n: {"file_path": n, "transform_matrix": _nerfstudio_pose(p), "mask_path": f"{Path(n).stem}.png"}
              for n, p in zip(names, poses)}
    write_json(folder / "nerfstudio" / "transforms.json", {
        "fl_x": cam.K[0, 0], "fl_y": cam.K[1, 1], "cx": cam.K[0, 2] + 0.5, "cy": cam.K[1, 2] + 0.5,
        "w": cam.width, "h": cam.height, **{f"k{i}": v for i, v in enumerate(cam.k, 1)},
        "camera_model": "OPENCV_FISHEYE", "frames": [frames[n] for n in lists["train"]],
        "test_frames": [frames[n] for n in lists["test"]]})


def write_scannetpp(out: str | Path, rooms: int = 2, frames: int = 10, seed: int = 0, detail: float = 2.5,
                    on_frame: Callable[[], None] | None = None, validation: int | None = None,
                    rescans: int = 0, stills: int = 2) -> list[str]:
    """Generate a ScanNet++-layout dataset under ``out``; returns the scene ids written.

    Args:
        rooms: scenes (10 hex digits each); every third from the second on (or the last ``validation``)
            is listed in ``splits/nvs_sem_val.txt``, the others in ``nvs_sem_train.txt``.
        frames: frames the JSON lists per scene (the video holds one more), 1920×1440 colour, 256×192 depth;
        stills: DSLR images per scene, 1752×1168 fisheye (few: each costs as much as a frame).
        seed: same seed → byte-identical files (on one install: the video is H.264 from PyAV's x264).
        rescans: must be 0: the release has no rescans.
    """
    if rescans:
        raise DataError("--rescans", f"is {rescans}, but ScanNet++ has no rescans (one capture per scene)",
                        "use --rescans 0 (configs/scannetpp.yaml)")
    out = Path(out)
    (out / "data").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    held_out, splits = held_out_rooms(rooms, validation), {"nvs_sem_train": [], "nvs_sem_val": [], "sem_test": []}
    written = []
    for r in range(rooms):
        scene = f"{int(rng.integers(0, 16 ** 10)):010x}"
        room = make_room(rng)
        mesh = build_mesh(room, detail, rng)
        anonymised = _write_scans(out / "data" / scene / "scans", scene, room, mesh, rng)
        poses, renderer = camera_path(room, frames + 1, rng), Renderer(mesh)
        _write_iphone(out / "data" / scene / "iphone", r, renderer, poses, rng, on_frame)
        dslr = np.random.default_rng([seed, r])  # its own stream: the iPhone files stay those of before
        _write_dslr(out / "data" / scene / "dslr", renderer, camera_path(room, stills, dslr),
                    int(dslr.integers(1, 9000)), anonymised)
        splits["nvs_sem_val" if r in held_out else "nvs_sem_train"].append(scene)
        written.append(scene)
    (out / "splits").mkdir(exist_ok=True)
    for name, ids in splits.items():
        (out / "splits" / f"{name}.txt").write_text("".join(f"{s}\n" for s in sorted(ids)))
    _write_metadata(out)
    return sorted(written)
