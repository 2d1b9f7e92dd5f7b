"""ScanNet v2: one accessor per scan, the only way sgprep reaches a scan's files.

Layout (see docs/conventions.md)::

    <root>/scannetv2-labels.combined.tsv   [scannetv2_{train,val,test}.txt]
    <root>/scans/sceneXXXX_YY/sceneXXXX_YY.sens  sceneXXXX_YY.txt  sceneXXXX_YY_vh_clean_2.ply
        sceneXXXX_YY_vh_clean_2.labels.ply  sceneXXXX_YY_vh_clean_2.0.010000.segs.json
        sceneXXXX_YY.aggregation.json   [color/ depth/ pose/ intrinsic/  (a SensReader export)]

A *room* is the ``sceneXXXX`` prefix; its scans ``_00``, ``_01``… share no coordinate frame and no
instance ids. Instance ids are ``aggregation objectId + 1``, so that 0 means unannotated as in 3RScan.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Iterator

import numpy as np

from sgprep.datasets.base import ObjectChanges, checked_groups
from sgprep.datasets.frames import Frame, read_pose
from sgprep.datasets.base import PREDICATES
from sgprep.datasets.splits import scannet_splits
from sgprep.errors import DataError, MissingFileError
from sgprep.geometry.camera import Camera, camera_problem
from sgprep.io.files import open_folder, read_regular
from sgprep.io.images import color_size, decode_color, decode_png16
from sgprep.io.ply import read_ply
from sgprep.io.sens import SensFile
from sgprep.io.text import load_json, parse_key_values, parse_matrix, parse_pose, read_table

LABEL_MAP_FILE = "scannetv2-labels.combined.tsv"
SCAN_RE = re.compile(r"^scene(\d{4})_(\d{2})$")
EXPORT_DIRS = ("color", "depth", "pose", "intrinsic")
META_KEYS = ("colorWidth", "colorHeight", "depthWidth", "depthHeight")
_REDOWNLOAD = "re-download it with ScanNet's download script"
_REEXPORT = "re-export the frames with SensReader"


@dataclass(frozen=True)
class ScanNetMesh:
    """``_vh_clean_2`` mesh with its annotation, scan's own (not axis-aligned) frame, metres.

    Attributes:
        points: (V, 3) float64.  faces: (F, 3) int32.  colors: (V, 3) uint8 RGB.
        nyu40: (V,) uint16 ``label`` of ``_vh_clean_2.labels.ply`` (0 = unlabelled).
        segments: (V,) int64 over-segment id.
        instance: (V,) uint16 instance id (aggregation ``objectId + 1``; 0 = unannotated).
    """

    points: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    nyu40: np.ndarray
    segments: np.ndarray
    instance: np.ndarray


@dataclass(frozen=True)
class ScanNetObject:
    """One aggregation segGroup: ``id`` (1-based sgprep instance id), raw label and its TSV classes.
    ScanNet has no global, Eigen13 or RIO27 ids and no attributes: they are 0 and empty."""

    id: int
    label: str
    nyu40: int
    segments: tuple[int, ...]
    global_id: int = 0
    eigen13: int = 0
    rio27: int = 0
    attributes: dict[str, list[str]] = field(default_factory=dict)


class ScanNet:
    """A ScanNet v2 root (``scans/`` plus the label TSV)."""

    name = "scannet"
    sideways = False
    has_reference = False
    has_rescans = True
    #: ScanNet annotates no relations; the derived ones use 3DSSG's predicate ids
    predicates = PREDICATES

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not (self.root / "scans").is_dir():
            raise DataError(self.root / "scans", "is missing", "pass --root the folder that holds scans/")

    @cached_property
    def label_map(self) -> dict[str, dict[str, str]]:
        """``scannetv2-labels.combined.tsv`` rows keyed by ``raw_category``."""
        rows = read_table(self.root / LABEL_MAP_FILE, ("raw_category", "nyu40id"),
                          "copy scannetv2-labels.combined.tsv from the ScanNet task data", "\t")
        return {r["raw_category"]: r for r in rows}

    @staticmethod
    def shared_files(root: Path) -> list[Path]:
        """The dataset-level files present under ``root`` (every scan's products may depend on them; the
        split lists are read afresh each time and shape no product)."""
        return [root / LABEL_MAP_FILE] if (root / LABEL_MAP_FILE).is_file() else []

    def validate(self) -> None:
        """Parse the dataset-level label TSV now: a broken root is one error, before any scan starts."""
        _ = self.label_map

    def ignored(self) -> list[Path]:
        """Entries of ``scans/`` that are not ``sceneXXXX_YY`` folders: no stage reads them."""
        return sorted(p for p in (self.root / "scans").iterdir() if not (SCAN_RE.match(p.name) and p.is_dir()))

    def scan_ids(self) -> list[str]:
        return sorted(p.name for p in (self.root / "scans").iterdir() if SCAN_RE.match(p.name) and p.is_dir())

    def rooms(self) -> dict[str, list[str]]:
        """Room id (``sceneXXXX``) → its scan ids, sorted."""
        out: dict[str, list[str]] = {}
        for s in self.scan_ids():
            out.setdefault(s[:9], []).append(s)
        return out

    def splits(self, scheme: str = "resplit") -> dict[str, list[str]]:
        return scannet_splits(self, scheme)

    def attribute_words(self, scan_ids: list[str]) -> set[str]:
        """ScanNet annotates no attributes."""
        return set()

    def label_nyu40(self) -> dict[str, int]:
        """From the label TSV (``nyu40id``; empty = 0)."""
        return {k: int(r["nyu40id"] or 0) for k, r in self.label_map.items()}

    def split(self, name: str) -> list[str] | None:
        """Scan ids of ``scannetv2_<name>.txt`` (train/val/test) at the root, or None if absent."""
        path = self.root / f"scannetv2_{name}.txt"
        return path.read_text().split() if path.is_file() else None

    def scan(self, scan_id: str) -> ScanNetScan:
        if not SCAN_RE.match(scan_id) or not (self.root / "scans" / scan_id).is_dir():
            raise DataError(self.root / "scans" / scan_id, "is not a scan folder", "check the scan id")
        return ScanNetScan(self, scan_id)

    def __iter__(self) -> Iterator[ScanNetScan]:
        return (self.scan(s) for s in self.scan_ids())


class ExportFolder:
    """Frames exported by SensReader: ``color/<i>.jpg``, ``depth/<i>.png``, ``pose/<i>.txt`` (a FrameSource)."""

    def __init__(self, folder: Path):
        self.folder = folder

    def where(self, index: int, kind: str) -> str:
        sub, ext = {"colour": ("color", "jpg"), "depth": ("depth", "png")}.get(kind, ("pose", "txt"))
        return str(self.folder / sub / f"{index}.{ext}")

    def color(self, index: int) -> np.ndarray:
        return self._decode(self.folder / "color" / f"{index}.jpg", decode_color)

    def color_size(self, index: int) -> tuple[int, int]:
        return self._decode(self.folder / "color" / f"{index}.jpg", color_size)

    def depth(self, index: int) -> np.ndarray:
        return self._decode(self.folder / "depth" / f"{index}.png", decode_png16)

    @staticmethod
    def _decode(path: Path, decode):
        data = read_regular(path, _REEXPORT, bounded=True)
        try:
            return decode(data)
        except ValueError as err:
            raise DataError(path, str(err), _REEXPORT) from None


class ScanNetScan:
    """One ScanNet scan: mesh, annotation, metadata and frames."""

    def __init__(self, dataset: ScanNet, scan_id: str):
        self.dataset = dataset
        self.scan_id = scan_id
        self.room_id = scan_id[:9]
        self.folder = open_folder(dataset.root / "scans" / scan_id)  # an unreadable folder costs this scan only

    def __repr__(self) -> str:
        return f"ScanNetScan({self.scan_id!r})"

    # -- files ---------------------------------------------------------------------------------
    def path(self, suffix: str) -> Path:
        """``<folder>/<scan_id><suffix>``, e.g. ``path('.sens')``."""
        return self.folder / f"{self.scan_id}{suffix}"

    @property
    def has_sens(self) -> bool:
        return self.path(".sens").is_file()

    @property
    def has_export(self) -> bool:
        return all((self.folder / d).is_dir() for d in EXPORT_DIRS)

    # -- geometry and annotation ---------------------------------------------------------------
    def meta(self) -> dict[str, str]:
        """``sceneXXXX_YY.txt`` fields (``axisAlignment``, sizes, intrinsics…); the image sizes must be there."""
        path = self.path(".txt")
        if not path.is_file():
            raise MissingFileError(path, _REDOWNLOAD)
        fields = parse_key_values(path, path.read_text(errors="replace"))
        lacking = [k for k in META_KEYS if k not in fields]
        if lacking:
            raise DataError(path, f"lacks {', '.join(lacking)} (truncated?)", _REDOWNLOAD)
        return fields

    @property
    def to_reference(self) -> None:
        """None: the scans of a ScanNet room share no frame."""
        return None

    def reference(self) -> None:
        """None: ScanNet has no reference scans."""
        return None

    def input_files(self) -> list[Path]:
        return ScanNet.shared_files(self.dataset.root) + sorted(p for p in self.folder.rglob("*") if p.is_file())

    def changes(self) -> ObjectChanges:
        """None known: the scans of a room share no instance ids."""
        return ObjectChanges()

    def relationships(self) -> None:
        """None: ScanNet annotates no relations (``sgprep graphs`` derives them geometrically)."""
        return None

    def object_boxes(self) -> dict:
        """Empty: ScanNet annotates no oriented boxes."""
        return {}

    def axis_alignment(self) -> np.ndarray:
        """(4, 4) row-major ``axisAlignment`` (identity when absent). Apply to mesh and poses alike, or to neither."""
        value = self.meta().get("axisAlignment")
        return np.eye(4) if value is None else parse_matrix(self.path(".txt"), "axisAlignment", value)

    def seg_groups(self) -> list[dict]:
        """The aggregation's segGroups, each with ``objectId``, ``label`` and ``segments`` (and ``id``
        where present) in their documented shape (:func:`~sgprep.datasets.base.checked_groups`)."""
        path = self.path(".aggregation.json")
        return checked_groups(path, load_json(path, "segGroups"), ("objectId", "label", "segments"), ("id",))

    def objects(self) -> dict[int, ScanNetObject]:
        """Aggregation segGroups by sgprep instance id (``objectId + 1``), labels mapped through the TSV."""
        path = self.path(".aggregation.json")
        label_map = self.dataset.label_map
        out = {}
        for g in self.seg_groups():
            label = g["label"]
            row = label_map.get(label)
            if row is None:
                raise DataError(path, f"label '{label}' is not a raw_category of {LABEL_MAP_FILE}",
                                "use the TSV that matches this ScanNet release")
            if int(g["objectId"]) + 1 in out:  # one of the two would be lost
                raise DataError(path, f"lists objectId {g['objectId']} twice", "give each segGroup its own objectId")
            out[int(g["objectId"]) + 1] = ScanNetObject(int(g["objectId"]) + 1, label, int(row["nyu40id"] or 0),
                                                        tuple(int(s) for s in g["segments"]))
        return out

    def mesh(self) -> ScanNetMesh:
        """Mesh + per-vertex nyu40 label, over-segment and instance id."""
        ply = read_ply(self.path("_vh_clean_2.ply"))
        if not len(ply.faces):
            raise DataError(self.path("_vh_clean_2.ply"), f"has {ply.num_vertices} vertices and no faces (an empty "
                            "mesh)", _REDOWNLOAD)
        labels_path = self.path("_vh_clean_2.labels.ply")
        labels = read_ply(labels_path)
        if labels.num_vertices != ply.num_vertices or "label" not in labels.vertex:
            raise DataError(labels_path, f"has {labels.num_vertices} vertices (mesh: {ply.num_vertices}) or no "
                            "'label' property", _REDOWNLOAD)
        segs_path = self.path("_vh_clean_2.0.010000.segs.json")
        segments = np.asarray(load_json(segs_path, "segIndices"), dtype=np.int64)
        if len(segments) != ply.num_vertices:
            raise DataError(segs_path, f"has {len(segments)} segIndices for {ply.num_vertices} vertices", _REDOWNLOAD)
        objects = self.objects()
        if objects and max(objects) > 65535:
            raise DataError(self.path(".aggregation.json"), f"has objectId {max(objects) - 1}: instance ids above "
                            "65535 do not fit sgprep's uint16 ids", "split the scan's annotation")
        instance = np.zeros(len(segments), np.uint16)
        order = np.argsort(segments, kind="stable")
        seg_sorted = segments[order]
        for obj in objects.values():
            lo = np.searchsorted(seg_sorted, obj.segments, "left")
            hi = np.searchsorted(seg_sorted, obj.segments, "right")
            for a, b in zip(lo, hi):
                instance[order[a:b]] = obj.id
        v = ply.vertex
        return ScanNetMesh(ply.points, ply.faces, np.stack([v["red"], v["green"], v["blue"]], 1),
                           labels.vertex["label"].astype(np.uint16), segments, instance)

    # -- frames --------------------------------------------------------------------------------
    @cached_property
    def sens(self) -> SensFile:
        return SensFile(self.path(".sens"))

    def cameras(self) -> tuple[Camera, Camera]:
        """(colour camera, depth camera) from the ``.sens`` header, else from ``intrinsic/``."""
        if self._frames_from_sens():
            h, where = self.sens.header, self.path(".sens")
            cams = (Camera(h.intrinsic_color, h.color_width, h.color_height),
                    Camera(h.intrinsic_depth, h.depth_width, h.depth_height))
        else:
            meta, where, cams = self.meta(), self.path(".txt"), []
            for kind in ("color", "depth"):
                path = self.folder / "intrinsic" / f"intrinsic_{kind}.txt"
                if not path.is_file():
                    raise MissingFileError(path, "re-export the frames with SensReader")
                k = parse_matrix(path, "intrinsic", path.read_text(errors="replace"))
                try:
                    cams.append(Camera(k, int(meta[f"{kind}Width"]), int(meta[f"{kind}Height"])))
                except ValueError as err:
                    raise DataError(where, f"has a non-numeric image size ({err})", _REDOWNLOAD) from None
        problem = camera_problem(cams[0]) or camera_problem(cams[1])
        if problem:
            raise DataError(where, problem, _REDOWNLOAD)
        return cams[0], cams[1]

    def _frames_from_sens(self) -> bool:
        """Frames come from the ``.sens`` file when there is one, else from a SensReader export."""
        if self.has_sens:
            return True
        if not self.has_export:
            raise MissingFileError(self.path(".sens"), "download the .sens file (there is no SensReader export either)")
        return False

    def frame_indices(self) -> list[int]:
        """Every frame of the ``.sens`` file; of an export, 0 … the highest index with a file below the
        scan's frame count (:meth:`stray_frames` are not frames of the scan)."""
        if self._frames_from_sens():
            return list(range(self.sens.header.num_frames))
        found, count = self._exported()
        present = [i for i in found if i < count]
        return list(range(max(present) + 1)) if present else []

    def stray_frames(self) -> list[int]:
        """Exported frame files at or beyond the scan's frame count: no stage reads them."""
        if self._frames_from_sens():
            return []
        found, count = self._exported()
        return [i for i in found if i >= count]

    def _exported(self) -> tuple[list[int], int]:
        """(sorted indices with an exported file, the frame count: ``numColorFrames`` of the scene's
        .txt, else the number of indices found)."""
        found = sorted({int(p.stem) for sub in ("color", "depth", "pose") for p in open_folder(self.folder / sub)
                        .iterdir() if p.stem.isdigit()})
        stated = self.meta().get("numColorFrames", "") if self.path(".txt").is_file() else ""
        return found, int(stated) if stated.isdigit() else len(found)

    def pose(self, index: int) -> np.ndarray:
        if self.has_sens:
            return self.sens.poses[index].copy()
        path = self.folder / "pose" / f"{index}.txt"
        return parse_pose(path, read_regular(path, _REEXPORT, bounded=True).decode("ascii", "replace"))

    def frames(self) -> Iterator[Frame]:
        """Stream the frames (from ``.sens`` when present, else from the export folders)."""
        color_cam, depth_cam = self.cameras()
        source = self.sens if self.has_sens else ExportFolder(self.folder)
        shift = self.sens.header.depth_shift if self.has_sens else 1000.0  # SensReader exports millimetres
        for i in self.frame_indices():
            pose, fault = read_pose(i, self.pose)
            yield Frame(i, pose, color_cam, depth_cam, source, shift, pose_fault=fault)
