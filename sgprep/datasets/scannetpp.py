"""ScanNet++ (v1/v2): one accessor per scene, from the release as downloaded (docs/datasets.md).

Layout::

    <root>/splits/{nvs_sem_train,nvs_sem_val,sem_test,…}.txt     one scene id per line
    <root>/metadata/semantic_classes.txt  instance_classes.txt
    <root>/metadata/semantic_benchmark/{top100.txt, top100_instance.txt, map_benchmark.csv}
    <root>/data/<scene>/scans/mesh_aligned_0.05.ply  mesh_aligned_0.05_mask.txt  segments.json  segments_anno.json
    <root>/data/<scene>/iphone/{rgb.mkv | rgb/frame_%06d.jpg}  depth.bin  pose_intrinsic_imu.json
                               [colmap/{cameras,images}.txt]

A scene is its own room: the release has no rescans, so no reference frames, no shared instance
ids and no temporal products. Instance id = ``segGroups[].objectId`` (> 0); 0 = unannotated or
anonymised (the vertices listed in ``mesh_aligned_0.05_mask.txt``).

**Frames** are the iPhone stream, named ``frame_%06d`` (index = video frame = depth frame), joined
by name. Poses: where ``iphone/colmap/`` exists, its ``images.txt`` (world-to-camera, inverted) and
``cameras.txt`` — the refined SfM poses the toolbox rasterises its official 2D semantics with, where
the ARKit ``aligned_pose`` sits slightly off the mesh (scannetpp#111) — and the frames are the
images COLMAP registers that the JSON also lists; otherwise every frame of
``pose_intrinsic_imu.json``, ``aligned_pose`` as camera-to-world in the mesh frame, OpenCV axes.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from sgprep.datasets.base import PREDICATES, ObjectChanges, OrientedBox, checked_groups, group_box
from sgprep.datasets.frames import Frame, read_pose
from sgprep.datasets.splits import scannetpp_splits
from sgprep.errors import DataError, MissingFileError
from sgprep.geometry.camera import Camera, camera_problem
from sgprep.io.colmap import read_cameras, read_images
from sgprep.io.files import open_folder, read_regular
from sgprep.io.images import color_size, decode_color
from sgprep.io.iphone import DEPTH_HEIGHT, DEPTH_WIDTH, DepthBin, Video
from sgprep.io.ply import read_ply
from sgprep.io.text import load_json, read_table

COLOR_SIZE = (1920, 1440)  # the iPhone's RGB (W, H), which the JSON intrinsics refer to
SCENE_RE = re.compile(r"^[0-9a-f]{10}$")
FRAME_RE = re.compile(r"^frame_(\d{6})$")
MESH_FILE, MASK_FILE = "mesh_aligned_0.05.ply", "mesh_aligned_0.05_mask.txt"
SEGMENTS_FILE, ANNOTATION_FILE = "segments.json", "segments_anno.json"
POSES_FILE = "pose_intrinsic_imu.json"
BENCHMARK = "metadata/semantic_benchmark"
CLASS_FILES = ("metadata/semantic_classes.txt", "metadata/instance_classes.txt", f"{BENCHMARK}/top100.txt",
               f"{BENCHMARK}/top100_instance.txt", f"{BENCHMARK}/map_benchmark.csv")
MAP_COLUMNS = ("class", "count", "semantic_map_to", "instance_map_to")
_REDOWNLOAD = "re-download the scene with the ScanNet++ download script"


@dataclass(frozen=True)
class ScanNetPPMesh:
    """``mesh_aligned_0.05.ply`` with its annotation, the mesh ("aligned") frame, metres, +Z up.

    Attributes:
        points: (V, 3) float64.  faces: (F, 3) int32.  colors: (V, 3) uint8 RGB.
        instance: (V,) uint16 ``objectId`` (0 = unannotated or anonymised).
        nyu40: (V,) uint16 zeros (ScanNet++ has no NYU40 labels).
        masked: (V,) bool, the anonymised vertices of ``mesh_aligned_0.05_mask.txt``.
    """

    points: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    instance: np.ndarray
    nyu40: np.ndarray
    masked: np.ndarray


@dataclass(frozen=True)
class ScanNetPPObject:
    """One segGroup: ``id`` = ``objectId``, the raw ``label``, its benchmark class (``benchmark``, the
    ``map_benchmark.csv`` target, None when dropped) and ``global_id`` = 1 + that class's line in
    ``top100.txt`` (0: not a benchmark class). No NYU40, Eigen13, RIO27 ids, no attributes."""

    id: int
    label: str
    benchmark: str | None
    global_id: int
    instance_class: bool
    nyu40: int = 0
    eigen13: int = 0
    rio27: int = 0
    attributes: dict[str, list[str]] = field(default_factory=dict)


class ScanNetPP:
    """A ScanNet++ root (``data/``, ``splits/``, ``metadata/``)."""

    name = "scannetpp"
    sideways = False
    has_reference = False
    has_rescans = False
    predicates = PREDICATES  # no annotated relations: the derived ones use 3DSSG's ids

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not (self.root / "data").is_dir():
            raise DataError(self.root / "data", "is missing", "pass --root the ScanNet++ folder that holds data/")

    @staticmethod
    def shared_files(root: Path) -> list[Path]:
        """The class lists and ``map_benchmark.csv`` present under ``root`` (split lists shape no product)."""
        return [root / f for f in CLASS_FILES if (root / f).is_file()]

    def _lines(self, name: str) -> list[str]:
        path = self.root / name
        text = read_regular(path, "download the ScanNet++ metadata/ folder").decode("utf-8", "replace")
        lines = [line.strip() for line in text.splitlines() if line.strip()]
        if not lines:
            raise DataError(path, "lists no class", "download the ScanNet++ metadata/ folder")
        return lines

    @cached_property
    def benchmark_classes(self) -> list[str]:
        """``top100.txt``: the semantic benchmark classes; a class index is its line."""
        return self._lines(f"{BENCHMARK}/top100.txt")

    @cached_property
    def instance_classes(self) -> set[str]:
        """``top100_instance.txt``: the benchmark classes that are instances."""
        return set(self._lines(f"{BENCHMARK}/top100_instance.txt"))

    @cached_property
    def label_map(self) -> dict[str, str | None]:
        """raw label → benchmark class of ``map_benchmark.csv``'s ``semantic_map_to``: empty keeps the
        name, ``None`` drops it (None), as the toolbox's ``map_semantic.py``."""
        rows = read_table(self.root / BENCHMARK / "map_benchmark.csv", MAP_COLUMNS[:3],
                          "download the ScanNet++ metadata/ folder")
        out = {}
        for r in rows:
            target = (r["semantic_map_to"] or "").strip()
            out[r["class"]] = None if target == "None" else (target or r["class"])
        return out

    def validate(self) -> None:
        """Parse the class lists and the benchmark map now: a broken root is one error, before any scene."""
        for name in ("semantic_classes.txt", "instance_classes.txt"):
            self._lines(f"metadata/{name}")
        _ = self.benchmark_classes, self.instance_classes, self.label_map

    def ignored(self) -> list[Path]:
        """Entries of ``data/`` that are not 10-hex-digit scene folders: no stage reads them."""
        return sorted(p for p in (self.root / "data").iterdir() if not (SCENE_RE.match(p.name) and p.is_dir()))

    def scan_ids(self) -> list[str]:
        return sorted(p.name for p in (self.root / "data").iterdir() if SCENE_RE.match(p.name) and p.is_dir())

    def rooms(self) -> dict[str, list[str]]:
        """Each scene is its own room (one capture session, no rescans)."""
        return {s: [s] for s in self.scan_ids()}

    def split(self, name: str) -> list[str]:
        """Scene ids of ``splits/<name>.txt`` (MissingFileError when absent, DataError for a line that is
        not a scene id: a held-out scene must never fall into train unnoticed)."""
        path = self.root / "splits" / f"{name}.txt"
        ids = read_regular(path, "download the ScanNet++ splits/ folder").decode("utf-8", "replace").split()
        bad = next((i for i in ids if not SCENE_RE.match(i)), None)
        if bad is not None:
            raise DataError(path, f"holds {bad[:20]!r}, not a scene id (10 hex digits)",
                            "download the ScanNet++ splits/ folder")
        return ids

    def splits(self, scheme: str = "resplit") -> dict[str, list[str]]:
        return scannetpp_splits(self, scheme)

    def attribute_words(self, scan_ids: list[str]) -> set[str]:
        """ScanNet++ annotates no attributes."""
        return set()

    def label_nyu40(self) -> dict[str, int]:
        """ScanNet++ maps no label to NYU40: every raw label is 0."""
        return {label: 0 for label in self.label_map}

    def benchmark_id(self, label: str) -> tuple[str | None, int]:
        """(benchmark class of a raw label, 1 + its line in ``top100.txt``; 0 when none), exact strings."""
        target = self.label_map.get(label, label)
        classes = {c: n for n, c in enumerate(self.benchmark_classes, 1)}
        return target, classes.get(target, 0) if target is not None else 0

    def scan(self, scan_id: str) -> ScanNetPPScan:
        return ScanNetPPScan(self, self.scene_id(scan_id))

    def scene_id(self, scan_id: str) -> str:
        """``scan_id`` if it names a scene folder of ``data/``, else a DataError."""
        if not SCENE_RE.match(scan_id) or not (self.root / "data" / scan_id).is_dir():
            raise DataError(self.root / "data" / scan_id, "is not a scene folder", "check the scene id")
        return scan_id


class ImageFiles:
    """Colour frames stored one image file a frame, ``path(index)``, decoded on demand and passed
    through ``transform`` (same size, e.g. an undistortion); a bad file is a DataError telling ``fix``."""

    def __init__(self, path: Callable[[int], Path], fix: str,
                 transform: Callable[[np.ndarray], np.ndarray] | None = None):
        self.path, self.fix, self.transform = path, fix, transform

    def _read(self, index: int) -> tuple[Path, bytes]:
        path = self.path(index)
        return path, read_regular(path, self.fix, bounded=True)

    def color(self, index: int) -> np.ndarray:
        path, data = self._read(index)
        try:
            image = decode_color(data)
            return self.transform(image) if self.transform else image
        except ValueError as err:
            raise DataError(path, str(err), self.fix) from None

    def color_size(self, index: int) -> tuple[int, int]:
        path, data = self._read(index)
        try:
            return color_size(data)
        except ValueError as err:
            raise DataError(path, str(err), self.fix) from None


class ExtractedFrames:
    """Colour from ``rgb/frame_%06d.jpg`` (the toolbox's extraction) or ``rgb.mkv``; depth from
    ``depth.bin`` (a FrameSource)."""

    def __init__(self, iphone: Path):
        self.iphone = iphone
        self.extracted = (iphone / "rgb").is_dir()
        self.video = None if self.extracted else Video(iphone / "rgb.mkv")
        self.files = ImageFiles(lambda i: iphone / "rgb" / f"frame_{i:06d}.jpg",
                                "extract the frames again with the toolbox")
        self.depth_bin = None

    def where(self, index: int, kind: str) -> str:
        if kind == "colour":
            return str(self.files.path(index)) if self.extracted else \
                f"{self.iphone / 'rgb.mkv'} frame {index}"
        return f"{self.iphone / ('depth.bin' if kind == 'depth' else POSES_FILE)} frame {index}"

    def color(self, index: int) -> np.ndarray:
        return self.files.color(index) if self.video is None else self.video.frame(index)

    def color_size(self, index: int) -> tuple[int, int]:
        if self.video is None:
            return self.files.color_size(index)
        if index >= self.video.count():
            self.video.frame(index)  # raises: the video ends before it
        return self.video.size()

    def depth(self, index: int) -> np.ndarray:
        if self.depth_bin is None:
            self.depth_bin = DepthBin(self.iphone / "depth.bin")
        return self.depth_bin.frame(index)


class ScanNetPPScan:
    """One ScanNet++ scene: laser-scan mesh, annotation and the iPhone stream."""

    def __init__(self, dataset: ScanNetPP, scan_id: str):
        self.dataset = dataset
        self.scan_id = scan_id
        self.room_id = scan_id
        self.folder = open_folder(dataset.root / "data" / scan_id)
        self.scans = self.folder / "scans"
        self.iphone = self.folder / "iphone"

    def __repr__(self) -> str:
        return f"ScanNetPPScan({self.scan_id!r})"

    to_reference = None  # no rescans: no reference frame

    def reference(self) -> None:
        """None: ScanNet++ has no rescans, hence no reference scans."""
        return None

    def changes(self) -> ObjectChanges:
        return ObjectChanges()

    def relationships(self) -> None:
        """None: no annotated relations (``sgprep graphs`` derives them geometrically)."""
        return None

    def axis_alignment(self) -> np.ndarray:
        """Identity: the "aligned" mesh frame is gravity-aligned already (+Z up)."""
        return np.eye(4)

    def input_files(self) -> list[Path]:
        return ScanNetPP.shared_files(self.dataset.root) + sorted(
            p for sub in (self.scans, self.iphone) if sub.is_dir() for p in sub.rglob("*") if p.is_file())

    # -- annotation ----------------------------------------------------------------------------
    def seg_groups(self) -> list[dict]:
        """``segments_anno.json`` segGroups with ``objectId``, ``label``, ``segments`` in their shape."""
        path = self.scans / ANNOTATION_FILE
        return checked_groups(path, load_json(path, "segGroups"), ("objectId", "label", "segments"), ("id",))

    def objects(self) -> dict[int, ScanNetPPObject]:
        """segGroups by instance id (``objectId``), each with its benchmark class."""
        path, out = self.scans / ANNOTATION_FILE, {}
        for g in self.seg_groups():
            oid = int(g["objectId"])
            if oid == 0 or oid > 65535 or oid in out:
                raise DataError(path, f"has objectId {oid} " + ("twice" if oid in out else "outside 1-65535"),
                                "give each segGroup its own objectId between 1 and 65535")
            target, class_id = self.dataset.benchmark_id(g["label"])
            out[oid] = ScanNetPPObject(oid, g["label"], target, class_id, target in self.dataset.instance_classes)
        return out

    def object_boxes(self) -> dict[int, OrientedBox]:
        """The annotated ``obb`` of each segGroup that has one: rows of ``normalizedAxes`` (3×3) are the box
        axes (the toolbox's ``R = normalizedAxes.reshape(3, 3).T`` holds them as columns)."""
        path, boxes = self.scans / ANNOTATION_FILE, {}
        for g in self.seg_groups():
            if "obb" in g:
                boxes[int(g["objectId"])] = group_box(path, g, g["objectId"])
        return boxes

    def masked_vertices(self, count: int) -> np.ndarray:
        """(V,) bool: the anonymised vertices of ``mesh_aligned_0.05_mask.txt`` (empty: none; absent: a
        MissingFileError, as the release always has it)."""
        path, masked = self.scans / MASK_FILE, np.zeros(count, bool)
        try:
            ids = np.array(read_regular(path, _REDOWNLOAD).split(), dtype=np.int64)
        except ValueError:
            raise DataError(path, "is not one vertex index a line", _REDOWNLOAD) from None
        if len(ids) and (ids.min() < 0 or ids.max() >= count):
            raise DataError(path, f"names vertex {int(ids.max() if ids.max() >= count else ids.min())}, outside the "
                            f"mesh's {count}", "use the mask and mesh of the same download")
        masked[ids] = True
        return masked

    def mesh(self) -> ScanNetPPMesh:
        """Mesh + per-vertex instance: each segGroup claims the vertices whose ``segIndices`` it lists;
        where groups overlap, the smallest group (fewest vertices; then the lower objectId) wins, as the
        official prep does; masked vertices are 0."""
        mesh_path, segs_path = self.scans / MESH_FILE, self.scans / SEGMENTS_FILE
        ply = read_ply(mesh_path)
        if not len(ply.faces) or not all(c in ply.vertex for c in ("red", "green", "blue")):
            raise DataError(mesh_path, "has no faces or no red/green/blue colours", _REDOWNLOAD)
        segments = np.asarray(load_json(segs_path, "segIndices"), dtype=np.int64)
        if len(segments) != ply.num_vertices:
            raise DataError(segs_path, f"has {len(segments)} segIndices for {ply.num_vertices} vertices", _REDOWNLOAD)
        known = set(np.unique(segments).tolist())
        claims = []
        for g in self.seg_groups():
            missing = [s for s in g["segments"] if s not in known]
            if missing:
                raise DataError(self.scans / ANNOTATION_FILE, f"segGroup {g['objectId']} names segment {missing[0]}, "
                                f"absent from {SEGMENTS_FILE} (a vertex beyond the mesh's {ply.num_vertices})",
                                "use the annotation and mesh of the same download")
            members = np.isin(segments, g["segments"])
            claims.append((-int(members.sum()), -int(g["objectId"]), members))
        instance = np.zeros(len(segments), np.uint16)
        for _, neg_id, members in sorted(claims, key=lambda c: c[:2]):  # largest first: smaller ones overwrite
            instance[members] = -neg_id
        masked = self.masked_vertices(len(segments))
        instance[masked] = 0
        v = ply.vertex
        return ScanNetPPMesh(ply.points, ply.faces, np.stack([v["red"], v["green"], v["blue"]], 1).astype(np.uint8),
                             instance, np.zeros(len(segments), np.uint16), masked)

    # -- frames --------------------------------------------------------------------------------
    @cached_property
    def listing(self) -> dict[str, dict]:
        """``pose_intrinsic_imu.json``: frame name → its entry (``intrinsic``, ``aligned_pose``, …)."""
        path = self.iphone / POSES_FILE
        data = load_json(path, kind=dict)
        if not isinstance(data, dict):
            raise DataError(path, "is not a JSON object keyed by frame name", _REDOWNLOAD)
        return {k: v for k, v in data.items() if FRAME_RE.match(k)}

    @property
    def has_colmap(self) -> bool:
        return (self.iphone / "colmap").is_dir()

    @cached_property
    def colmap(self) -> dict[str, tuple[np.ndarray, int]]:
        """COLMAP's registered images: frame name (no ``.jpg``) → (camera-to-world, camera id)."""
        images = {Path(k).stem: v for k, v in read_images(self.colmap_images).items()}
        if not images:
            raise DataError(self.colmap_images, "registers no image", _REDOWNLOAD)
        return images

    stray_reason = f"that {POSES_FILE} does not list, not frames of this capture"
    stray_fix = "use colmap/ and the JSON of the same download"

    @property
    def colmap_images(self) -> Path:
        return self.iphone / "colmap" / "images.txt"

    def stray_images(self) -> list[str]:
        """COLMAP images the JSON does not list: not frames of this capture (no stage reads them)."""
        return sorted(set(self.colmap) - set(self.listing)) if self.has_colmap else []

    def cameras(self) -> tuple[Camera, Camera]:
        """(colour, depth 256×192): COLMAP's camera (its distortion ignored, as the toolbox does: it is
        small) where ``colmap/`` is, else the first JSON frame's ``intrinsic`` at the iPhone's 1920×1440;
        depth K is colour K scaled about pixel centres."""
        if self.has_colmap:
            where = self.iphone / "colmap" / "cameras.txt"
            cams = read_cameras(where)
            if not cams:
                raise DataError(where, "lists no camera", _REDOWNLOAD)
            cam = cams[min(cams)]
            color = Camera(cam.K, cam.width, cam.height)
        else:
            where = self.iphone / POSES_FILE
            entry = next(iter(self.listing.values()), None)
            try:
                k = np.asarray(entry["intrinsic"], float).reshape(3, 3)
            except (TypeError, KeyError, ValueError):
                raise DataError(where, "has no frame with a 3×3 'intrinsic'", _REDOWNLOAD) from None
            color = Camera(k, *COLOR_SIZE)
        problem = camera_problem(color)
        if problem:
            raise DataError(where, problem, _REDOWNLOAD)
        return color, color.scaled(DEPTH_WIDTH, DEPTH_HEIGHT)

    def frame_indices(self) -> list[int]:
        """Frame numbers of the COLMAP images the JSON lists (with ``colmap/``), else of every JSON frame."""
        names = [n for n in self.listing if n in self.colmap] if self.has_colmap else list(self.listing)
        return sorted(int(FRAME_RE.match(n).group(1)) for n in names)

    def pose(self, index: int) -> np.ndarray:
        """(4, 4) camera-to-world of frame ``index`` (COLMAP's inverted, or the JSON's ``aligned_pose``)."""
        name = f"frame_{index:06d}"
        if self.has_colmap:
            return self.colmap[name][0].copy()
        path = self.iphone / POSES_FILE
        try:
            return np.asarray(self.listing[name]["aligned_pose"], dtype=np.float64).reshape(4, 4)
        except KeyError:
            raise MissingFileError(path, _REDOWNLOAD) from None
        except (TypeError, ValueError):
            raise DataError(path, f"{name} has no 4×4 numeric 'aligned_pose'", _REDOWNLOAD) from None

    def frames(self) -> Iterator[Frame]:
        """Stream the posed frames, colour from ``rgb/`` (extracted) or ``rgb.mkv``, depth from ``depth.bin``."""
        color_cam, depth_cam = self.cameras()
        source = ExtractedFrames(self.iphone)
        if source.video is not None:
            source.video.size()  # missing or not a video: the scene fails, as for a sequence.zip
        for i in self.frame_indices():
            pose, fault = read_pose(i, self.pose)
            yield Frame(i, pose, color_cam, depth_cam, source, 1000.0, pose_fault=fault)
