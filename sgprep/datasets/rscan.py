"""3RScan v2 + 3DSSG: one accessor per scan, the only way sgprep reaches a scan's files.

Layout (see docs/conventions.md)::

    <root>/3RScan.json  objects.json  relationships.json  relationships.txt  [classes.txt]
    <root>/<scan_id>/mesh.refined.v2.obj  mesh.refined.mtl  mesh.refined_0.png
                     labels.instances.annotated.v2.ply  mesh.refined.0.010000.segs.v2.json
                     semseg.v2.json  sequence.zip (or an unzipped sequence/)
"""

from __future__ import annotations

import re
import zipfile
import zlib
from collections import Counter
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Iterator

import numpy as np

from sgprep.datasets.base import (ObjectChanges, OrientedBox, Relationship, RigidChange, checked_groups, group_box,
                                 safe_id)
from sgprep.datasets.frames import Frame, read_pose
from sgprep.datasets.splits import rscan_splits
from sgprep.errors import DataError, MissingFileError
from sgprep.geometry.camera import Camera, camera_problem
from sgprep.geometry.transforms import matrix_from_column_major, rigid_problem
from sgprep.io.files import check_size, open_folder, read_regular
from sgprep.io.images import HEADER_BYTES, color_size, decode_color, decode_pgm16
from sgprep.io.obj import read_obj
from sgprep.io.ply import read_ply
from sgprep.io.text import load_json, parse_key_values, parse_matrix, parse_pose

META_FILE = "3RScan.json"
OBJECTS_FILE = "objects.json"
RELATIONSHIPS_FILE = "relationships.json"
PREDICATES_FILE = "relationships.txt"
MAPPING_FILE = "3RScan.v2 Semantic Classes - Mapping.csv"
OBJ_FILE = "mesh.refined.v2.obj"
MTL_FILE = "mesh.refined.mtl"
TEXTURE_FILE = "mesh.refined_0.png"
LABELS_FILE = "labels.instances.annotated.v2.ply"
SEGS_FILE = "mesh.refined.0.010000.segs.v2.json"
SEMSEG_FILE = "semseg.v2.json"
SEQUENCE_ZIP = "sequence.zip"
SEQUENCE_DIR = "sequence"
INFO_FILE = "_info.txt"
#: The v2 labels PLY vertex properties, in file order.
LABEL_PROPERTIES = [("x", "float"), ("y", "float"), ("z", "float"), ("red", "uchar"), ("green", "uchar"),
                    ("blue", "uchar"), ("objectId", "ushort"), ("globalId", "ushort"), ("NYU40", "uchar"),
                    ("Eigen13", "uchar"), ("RIO27", "uchar")]
FRAME_RE = re.compile(r"^frame-(\d{6})\.(color\.jpg|depth\.pgm|pose\.txt)$")
_REDOWNLOAD = "re-download it from the 3RScan/3DSSG release"
_RESEQUENCE = "re-download sequence.zip"
#: ``3RScan.json`` scene types, exactly as the release writes them.
SCENE_TYPES = ("train", "validation", "test")



@dataclass(frozen=True)
class LabeledMesh:
    """The annotated scan mesh (``labels.instances.annotated.v2.ply``), scan's own frame, metres.

    Attributes:
        points: (V, 3) float64 vertex positions.
        faces: (F, 3) int32 triangles.
        colors: (V, 3) uint8 RGB (= the instance's ``ply_color``).
        instance: (V,) uint16 instance id (``objectId``; 0 = unannotated).
        global_id, nyu40, eigen13, rio27: (V,) class ids of the vertex's instance.
    """

    points: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    instance: np.ndarray
    global_id: np.ndarray
    nyu40: np.ndarray
    eigen13: np.ndarray
    rio27: np.ndarray


@dataclass(frozen=True)
class ObjectRecord:
    """An ``objects.json`` object with its string scalars parsed (``"12"`` → 12)."""

    id: int
    global_id: int
    label: str
    ply_color: str
    nyu40: int
    eigen13: int
    rio27: int
    attributes: dict[str, list[str]] = field(default_factory=dict)
    affordances: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class SequenceInfo:
    """``_info.txt``: cameras of the raw (sideways) colour and depth images, depth scale, frame count."""

    color_camera: Camera
    depth_camera: Camera
    depth_shift: float
    num_frames: int
    fields: dict[str, str]


class Sequence:
    """A scan's ``sequence.zip`` (read in place) or unzipped ``sequence/`` folder."""

    def __init__(self, path: Path):
        self.path = path
        self._zip: zipfile.ZipFile | None = None
        if path.suffix == ".zip":
            try:
                self._zip = zipfile.ZipFile(path)
                names = self._zip.namelist()
            except (zipfile.BadZipFile, OSError) as err:
                raise DataError(path, f"is not a readable zip ({err})", "re-download sequence.zip") from None
            twice = sorted(n for n, k in Counter(names).items() if k > 1)
            if twice:  # which copy is meant is unknowable
                raise DataError(path, f"holds {len(twice)} member name(s) twice, e.g. {twice[0]}", _RESEQUENCE)
            if any("/" in n for n in names if n.endswith(INFO_FILE)) and INFO_FILE not in names:
                raise DataError(path, "keeps its files in a sub-folder; sequence.zip must be flat",
                                "re-zip the frames at the archive root")
        else:
            names = sorted(p.name for p in open_folder(path).iterdir())
        self.names = set(names)

    def read(self, name: str) -> bytes:
        """Member ``name``'s bytes. A member larger than its kind can hold (what its image header
        says, :func:`~sgprep.io.files.size_bound`) is refused before it is inflated, and one that the
        zip library cannot decompress (deflate64, …) is unreadable: both name the member."""
        where = f"{self.path}/{name}"
        if self._zip is None:
            return read_regular(self.path / name, _RESEQUENCE, bounded=True)
        try:
            info = self._zip.getinfo(name)
            with self._zip.open(info) as fh:
                head = fh.read(HEADER_BYTES)
                check_size(where, info.file_size, head, _RESEQUENCE)
                return head + fh.read()
        except KeyError:
            raise MissingFileError(where, _RESEQUENCE) from None
        except (NotImplementedError, RuntimeError) as err:  # zipfile: an unsupported method, an encrypted member
            raise DataError(where, f"is stored in a way sgprep cannot read ({err})",
                            "re-zip sequence.zip with deflate and no password (zip -r)") from None
        except (zipfile.BadZipFile, OSError, EOFError, zlib.error) as err:
            raise DataError(self.path, f"member '{name}' is unreadable ({err})", _RESEQUENCE) from None

    def where(self, index: int, kind: str) -> str:
        return f"{self.path}/frame-{index:06d}.{ {'colour': 'color.jpg', 'depth': 'depth.pgm'}.get(kind, 'pose.txt')}"

    def color(self, index: int) -> np.ndarray:
        return self._decode(f"frame-{index:06d}.color.jpg", decode_color)

    def color_size(self, index: int) -> tuple[int, int]:
        return self._decode(f"frame-{index:06d}.color.jpg", color_size)

    def _decode(self, name: str, decode):
        try:
            return decode(self.read(name))
        except ValueError as err:
            raise DataError(f"{self.path}/{name}", str(err), _RESEQUENCE) from None

    def depth(self, index: int) -> np.ndarray:
        return self._decode(f"frame-{index:06d}.depth.pgm", decode_pgm16)

    def close(self) -> None:
        if self._zip is not None:
            self._zip.close()


class RScan:
    """A 3RScan (+3DSSG) dataset root. Parses the dataset-level JSON files once, on first use."""

    name = "3rscan"
    sideways = True
    has_reference = True
    has_rescans = True

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(self.root, "is not a directory", "pass --root the folder that holds 3RScan.json")

    @cached_property
    def meta(self) -> list[dict]:
        """``3RScan.json``: one entry per reference scan, its rescans under ``scans``."""
        data = load_json(self.root / META_FILE)
        if not isinstance(data, list):
            raise DataError(self.root / META_FILE, "must be a JSON array of scenes")
        return data

    @cached_property
    def _scan_meta(self) -> dict[str, tuple[dict, dict | None]]:
        """scan id → (its scene entry, its rescan entry or None for a reference). Every scene's
        ``type`` must be one of :data:`SCENE_TYPES`: a misspelt one would leave its rooms in no split."""
        out = {}
        try:
            for scene in self.meta:
                if scene.get("type", "") not in SCENE_TYPES:
                    raise DataError(self.root / META_FILE, f"scene {scene['reference']} has type {scene['type']!r}, "
                                    f"not one of {', '.join(SCENE_TYPES)}", "write the type as the release does")
                for sid, rescan in [(scene["reference"], None)] + [(r["reference"], r) for r in scene.get("scans", [])]:
                    out.setdefault(str(sid), []).append((scene, rescan))
        except (KeyError, TypeError, AttributeError) as err:
            raise DataError(self.root / META_FILE, f"has a scene or rescan without its 'reference' id ({err!r})",
                            _REDOWNLOAD) from None
        self._listed_twice = {sid: entries for sid, entries in out.items() if len(entries) > 1}
        return {sid: entries[0] for sid, entries in out.items()}

    def listed_twice(self) -> dict[str, list[str]]:
        """Scan id → the references it is listed under, for every scan ``3RScan.json`` lists more than
        once (a reference as its own rescan, a rescan under two references): which entry is meant is
        unknowable, so no stage reads such a scan (nor, for a reference, its rescans)."""
        _ = self._scan_meta
        return {sid: [scene["reference"] for scene, _ in entries] for sid, entries in self._listed_twice.items()}

    @cached_property
    def _objects(self) -> dict[str, list[dict]]:
        return _per_scan(self.root / OBJECTS_FILE, "objects")

    @staticmethod
    def shared_files(root: Path) -> list[Path]:
        """The dataset-level files present under ``root`` (every scan's products may depend on them)."""
        names = (META_FILE, OBJECTS_FILE, RELATIONSHIPS_FILE, PREDICATES_FILE, MAPPING_FILE)
        return [root / n for n in names if (root / n).is_file()]

    def validate(self) -> None:
        """Parse every dataset-level file now (``3RScan.json``, ``objects.json``, ``relationships.json``,
        ``relationships.txt``, the mapping CSV when present) and check that every annotated
        relationship's predicate is its line of ``relationships.txt``: a broken root is one error,
        before any scan starts."""
        _ = self._scan_meta, self._objects, self.class_mapping
        predicates = self.predicates
        for scan_id, entries in self._relationships.items():
            for entry in entries:
                ok = isinstance(entry, list) and len(entry) == 4 and all(isinstance(v, int) for v in entry[:3])
                if not ok or not 0 <= entry[2] < len(predicates) or predicates[entry[2]] != entry[3]:
                    raise DataError(self.root / RELATIONSHIPS_FILE, f"scan {scan_id}: relationship {entry!r} is not "
                                    f"[subject, object, predicate id, its line of {PREDICATES_FILE}]",
                                    "use relationships.json and relationships.txt of the same 3DSSG release")

    def scan_entry(self, scan_id: str) -> tuple[dict, dict | None]:
        """The ``3RScan.json`` entries of a scan: (its scene, its rescan entry or None for a reference)."""
        return self._scan_meta[scan_id]

    def relationship_entries(self, scan_id: str) -> list:
        """The raw ``relationships.json`` entries of a scan (empty if it has none)."""
        return self._relationships.get(scan_id, [])

    def object_entries(self, scan_id: str) -> list[dict] | None:
        """The raw ``objects.json`` entries of a scan (string scalars unparsed); None if it has none."""
        return self._objects.get(scan_id)

    @cached_property
    def _relationships(self) -> dict[str, list]:
        return _per_scan(self.root / RELATIONSHIPS_FILE, "relationships")

    @cached_property
    def predicates(self) -> list[str]:
        """``relationships.txt``: predicate names; a predicate id is its 0-based line index (0 = ``none``)."""
        path = self.root / PREDICATES_FILE
        if not path.is_file():
            raise MissingFileError(path, "copy relationships.txt from the 3DSSG release")
        names = [line.strip() for line in path.read_text(errors="replace").splitlines() if line.strip()]
        if not names or names[0] != "none":
            raise DataError(path, "must list the predicates one per line, 'none' first", "copy it from the 3DSSG release")
        return names

    @cached_property
    def class_mapping(self) -> dict[int, tuple[str, int, int, int]] | None:
        """Optional v2 mapping CSV: global id → (label, NYU40, Eigen13, RIO27); None when absent."""
        path = self.root / MAPPING_FILE
        if not path.is_file():
            return None
        out = {}
        for n, line in enumerate(path.read_text().splitlines()[1:], 2):
            cols = line.split(",")
            try:
                out[int(cols[0])] = (cols[1], int(cols[2]), int(cols[4]), int(cols[6]))
            except (IndexError, ValueError):
                raise DataError(path, f"line {n} is malformed", _REDOWNLOAD) from None
        return out

    def scan_ids(self) -> list[str]:
        """All scans of ``3RScan.json`` (each reference followed by its rescans), in file order."""
        return list(self._scan_meta)

    def references(self) -> list[str]:
        return [scene["reference"] for scene in self.meta]

    def rooms(self) -> dict[str, list[str]]:
        """Reference scan id → the reference followed by its rescans (a room is one reference)."""
        first = self._scan_meta  # a scan listed twice stays in the room of its first listing (and fails)
        return {scene["reference"]: [scene["reference"]] + [s["reference"] for s in scene.get("scans", [])
                                                            if first[s["reference"]][1] is s]
                for scene in self.meta}

    def splits(self, scheme: str = "resplit") -> dict[str, list[str]]:
        return rscan_splits(self, scheme)

    def attribute_words(self, scan_ids: list[str]) -> set[str]:
        return {w for s in scan_ids for obj in self.scan(s).objects().values()
                for values in obj.attributes.values() for w in values}

    def label_nyu40(self) -> dict[str, int]:
        """From the optional mapping CSV; empty without it."""
        return {label: nyu for label, nyu, _, _ in (self.class_mapping or {}).values()}

    def scan(self, scan_id: str) -> RScanScan:
        if scan_id not in self._scan_meta:
            raise DataError(self.root / META_FILE, f"does not list scan '{scan_id}'", "check the scan id")
        for sid in {scan_id, self._scan_meta[scan_id][0]["reference"]}:
            if sid in self._listed_twice:
                raise DataError(self.root / META_FILE, f"lists scan {sid} more than once (under the references "
                                f"{', '.join(self.listed_twice()[sid])})", "list each scan once, a rescan under "
                                "its one reference")
        if not safe_id(scan_id):
            raise DataError(self.root / META_FILE, f"lists the scan id {scan_id!r}, which is not a plain folder name "
                            "(it could reach outside the dataset root)", "fix the id in 3RScan.json")
        return RScanScan(self, scan_id)

    def ignored(self) -> list[Path]:
        """Folders of the root that 3RScan.json does not list: no stage reads them."""
        listed = set(self._scan_meta)
        return sorted(p for p in self.root.iterdir() if p.is_dir() and p.name not in listed)

    def __iter__(self) -> Iterator[RScanScan]:
        return (self.scan(s) for s in self.scan_ids())


def _sequence_difference(zipped: Path, folder: Path) -> str:
    """How a sequence.zip and an unzipped sequence/ differ (member names and sizes), or ''."""
    try:
        with zipfile.ZipFile(zipped) as zf:
            in_zip = {i.filename: i.file_size for i in zf.infolist() if not i.is_dir()}
    except (zipfile.BadZipFile, OSError) as err:
        return f"the zip is unreadable: {err}"
    on_disk = {p.name: p.stat().st_size for p in folder.iterdir() if p.is_file()}
    if in_zip == on_disk:
        return ""
    names = sorted(set(in_zip) ^ set(on_disk)) or sorted(n for n in in_zip if in_zip[n] != on_disk[n])
    return f"e.g. {names[0]}; {len(names)} file(s) in all"


def _words(value, kind: type):
    """objects.json ``attributes`` ({category: [word, …]}) or ``affordances`` ([word, …]), checked: a
    string where a list belongs would otherwise be read letter by letter."""
    lists = value.values() if kind is dict and isinstance(value, dict) else [value]
    if not isinstance(value, kind) or not all(isinstance(v, list) and all(isinstance(w, str) for w in v)
                                              for v in lists):
        raise TypeError(f"expected {'{category: [words]}' if kind is dict else '[words]'}, got {value!r}"[:120])
    return kind(value)


def _per_scan(path: Path, key: str) -> dict[str, list]:
    """``{"scans": [{"scan": id, key: [...]}, …]}`` (objects.json, relationships.json) → id → list."""
    try:
        return {str(s["scan"]): list(s[key]) for s in load_json(path, "scans")}
    except (KeyError, TypeError) as err:
        raise DataError(path, f"is not {{'scans': [{{'scan': id, '{key}': [...]}}]}} ({err!r})", _REDOWNLOAD) from None


class RScanScan:
    """One 3RScan scan (reference or rescan): its files, annotations, frames and alignment."""

    def __init__(self, dataset: RScan, scan_id: str):
        self.dataset = dataset
        self.scan_id = scan_id
        self.folder = open_folder(dataset.root / scan_id)  # an unreadable folder costs this scan only
        self._scene, self._rescan = dataset.scan_entry(scan_id)
        if self._rescan is not None:
            self._validate_rescan()
        self._objects_listed_once()

    def _objects_listed_once(self) -> None:
        """An object id twice in the scan's ``objects.json`` entry is ambiguous (which entry is meant
        is unknowable): the scan fails wherever it is opened (check, project, graphs), whether or not
        that stage reads its objects (project reads only a rescan's reference's)."""
        ids = []
        for o in self.dataset.object_entries(self.scan_id) or []:
            try:
                ids.append(int(o["id"]))
            except (KeyError, ValueError, TypeError):
                continue  # malformed: objects() names it
        twice = sorted(i for i, n in Counter(ids).items() if n > 1)
        if twice:
            raise DataError(self.dataset.root / OBJECTS_FILE, f"scan {self.scan_id} lists object id {twice[0]} twice",
                            "list each object once")

    def _validate_rescan(self) -> None:
        """The rescan's 3RScan.json entry: rigid transforms, integer instance ids (a rescan whose
        alignment does not parse is unusable, so no stage reads it)."""
        where, sid = self.dataset.root / META_FILE, self.scan_id
        matrices = [("transform", self._rescan["transform"])] if "transform" in self._rescan else []
        try:
            for r in self._rescan.get("rigid", []):
                int(r["instance_reference"]), int(r["instance_rescan"]), int(r.get("symmetry", 0))
                matrices.append((f"rigid transform of instance {r['instance_reference']}", r["transform"]))
            [int(i) for i in self._rescan.get("nonrigid", []) + self._rescan.get("removed", [])]
            problems = [(what, rigid_problem(matrix_from_column_major(m))) for what, m in matrices]
        except (KeyError, TypeError, ValueError) as err:
            raise DataError(where, f"rescan {sid}: malformed entry ({err!r})", _REDOWNLOAD) from None
        for what, problem in problems:
            if problem:
                raise DataError(where, f"rescan {sid}: {what} (read column-major) {problem}",
                                "store the 16 numbers column-major, translation at indices 12-14, in metres")

    def __repr__(self) -> str:
        return f"RScanScan({self.scan_id!r})"

    # -- files ---------------------------------------------------------------------------------
    def path(self, name: str) -> Path:
        return self.folder / name

    @property
    def sequence_path(self) -> Path:
        """``sequence.zip`` if present, else the unzipped ``sequence/`` folder. When both exist they must
        hold the same files (names and sizes): which one is meant is otherwise unknowable."""
        zipped, folder = self.path(SEQUENCE_ZIP), self.path(SEQUENCE_DIR)
        if zipped.is_file() and folder.is_dir():
            differ = _sequence_difference(zipped, folder)
            if differ:
                raise DataError(folder, f"and {SEQUENCE_ZIP} both exist and differ ({differ})",
                                "remove the one that is not the release's")
        return zipped if zipped.is_file() or not folder.is_dir() else folder

    # -- identity and alignment ----------------------------------------------------------------
    @property
    def reference_id(self) -> str:
        return self._scene["reference"]

    @property
    def room_id(self) -> str:
        """A room is a reference scan and its rescans."""
        return self.reference_id

    def reference(self) -> RScanScan:
        return self if self.is_reference else self.dataset.scan(self.reference_id)

    @property
    def is_reference(self) -> bool:
        return self._rescan is None

    @property
    def split(self) -> str:
        """``3RScan.json`` type of the scene: ``train``, ``validation`` or ``test``."""
        return self._scene.get("type", "")

    @property
    def to_reference(self) -> np.ndarray | None:
        """(4, 4) rescan → reference transform (identity for a reference); None if unpublished (test)."""
        if self._rescan is None:
            return np.eye(4)
        t = self._rescan.get("transform")
        return None if t is None else matrix_from_column_major(t)

    @property
    def rigid(self) -> list[RigidChange]:
        return [RigidChange(int(r["instance_reference"]), int(r["instance_rescan"]), int(r.get("symmetry", 0)),
                            matrix_from_column_major(r["transform"]))
                for r in (self._rescan or {}).get("rigid", [])]

    @property
    def nonrigid(self) -> set[int]:
        return {int(i) for i in (self._rescan or {}).get("nonrigid", [])}

    @property
    def removed(self) -> set[int]:
        return {int(i) for i in (self._rescan or {}).get("removed", [])}

    def input_files(self) -> list[Path]:
        return RScan.shared_files(self.dataset.root) + sorted(p for p in self.folder.rglob("*") if p.is_file())

    def changes(self) -> ObjectChanges:
        return ObjectChanges(tuple(self.rigid), frozenset(self.nonrigid), frozenset(self.removed))

    def axis_alignment(self) -> np.ndarray:
        """Identity: 3RScan meshes are gravity-aligned (+Z up) as stored."""
        return np.eye(4)

    # -- geometry and annotation ---------------------------------------------------------------
    def mesh(self) -> LabeledMesh:
        path = self.path(LABELS_FILE)
        ply = read_ply(path)
        if ply.properties != LABEL_PROPERTIES:
            raise DataError(path, f"vertex properties {[n for n, _ in ply.properties]} are not the 3RScan v2 "
                            "list", "use the v2 release (ASCII labels.instances.annotated.v2.ply)")
        if not len(ply.faces):
            raise DataError(path, f"has {ply.num_vertices} vertices and no faces (an empty mesh)", _REDOWNLOAD)
        v = ply.vertex
        return LabeledMesh(ply.points, ply.faces, np.stack([v["red"], v["green"], v["blue"]], 1), v["objectId"],
                           v["globalId"], v["NYU40"], v["Eigen13"], v["RIO27"])

    def obj_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """(V, 3) vertices and (F, 3) faces of ``mesh.refined.v2.obj`` (same geometry as :meth:`mesh`)."""
        return read_obj(self.path(OBJ_FILE))

    def segments(self) -> np.ndarray:
        """(V,) int64 over-segment id of every mesh vertex (``segIndices``)."""
        return np.asarray(load_json(self.path(SEGS_FILE), "segIndices"), dtype=np.int64)

    def seg_groups(self) -> list[dict]:
        """``semseg.v2.json`` segGroups, as stored (``id``, ``objectId``, ``label``, ``segments``, ``obb``…),
        each with ``id`` and ``segments`` (and ``objectId``, ``label`` where present) in their
        documented shape (:func:`~sgprep.datasets.base.checked_groups`)."""
        path = self.path(SEMSEG_FILE)
        return checked_groups(path, load_json(path, "segGroups"), ("id", "segments"), ("objectId", "label"))

    def object_boxes(self) -> dict[int, OrientedBox]:
        """The annotated ``obb`` of every segGroup that has one, by instance id."""
        path = self.path(SEMSEG_FILE)
        boxes = {}
        for group in self.seg_groups():
            if "obb" in group:
                boxes[int(group["id"])] = group_box(path, group, group.get("id"))
        return boxes

    def objects(self) -> dict[int, ObjectRecord]:
        """``objects.json`` entries of this scan by instance id."""
        path = self.dataset.root / OBJECTS_FILE
        records = self.dataset.object_entries(self.scan_id)
        if records is None:
            raise DataError(path, f"has no entry for scan {self.scan_id}", _REDOWNLOAD)
        out = {}
        for o in records:
            try:
                rec = ObjectRecord(int(o["id"]), int(o["global_id"]), o["label"], o["ply_color"], int(o["nyu40"]),
                                   int(o["eigen13"]), int(o["rio27"]), _words(o.get("attributes", {}), dict),
                                   _words(o.get("affordances", []), list))
            except (KeyError, ValueError, TypeError, AttributeError) as err:
                raise DataError(path, f"scan {self.scan_id}: object {o.get('id')!r} is malformed ({err!r})",
                                _REDOWNLOAD) from None
            out[rec.id] = rec  # each id once: checked when the scan was opened
        return out

    def relationships(self) -> list[Relationship]:
        """``relationships.json`` entries of this scan (empty if the scan has none)."""
        return [Relationship(int(s), int(o), int(p), str(n))
                for s, o, p, n in self.dataset.relationship_entries(self.scan_id)]

    # -- frames --------------------------------------------------------------------------------
    @cached_property
    def sequence(self) -> Sequence:
        path = self.sequence_path
        if not path.exists():
            raise DataError(self.path(SEQUENCE_ZIP), "is missing (and there is no sequence/ folder)",
                            "download sequence.zip for this scan")
        return Sequence(path)

    def info(self) -> SequenceInfo:
        """``_info.txt``, parsed once per scan accessor."""
        return self._info

    @cached_property
    def _info(self) -> SequenceInfo:
        path = self.sequence.path / INFO_FILE
        f = parse_key_values(path, self.sequence.read(INFO_FILE).decode("ascii", "replace"))
        try:
            cw, ch, dw, dh = (int(f[k]) for k in ("m_colorWidth", "m_colorHeight", "m_depthWidth", "m_depthHeight"))
            info = SequenceInfo(
                Camera(parse_matrix(path, "m_calibrationColorIntrinsic", f["m_calibrationColorIntrinsic"]), cw, ch),
                Camera(parse_matrix(path, "m_calibrationDepthIntrinsic", f["m_calibrationDepthIntrinsic"]), dw, dh),
                float(f["m_depthShift"]), int(f["m_frames.size"]), f)
        except KeyError as err:
            raise DataError(path, f"lacks the key {err}", "re-download sequence.zip") from None
        except ValueError as err:
            raise DataError(path, f"has a non-numeric value ({err})", "re-download sequence.zip") from None
        problem = camera_problem(info.color_camera) or camera_problem(info.depth_camera)
        if problem or not (np.isfinite(info.depth_shift) and info.depth_shift > 0):
            raise DataError(path, problem or f"has m_depthShift = {info.depth_shift}, expected > 0",
                            "re-download sequence.zip")
        return info

    def cameras(self) -> tuple[Camera, Camera]:
        """(colour, depth) cameras of the raw sideways frames, from ``_info.txt``."""
        info = self.info()
        return info.color_camera, info.depth_camera

    def frame_files(self) -> dict[int, set[str]]:
        """Frame index → the kinds of file it has (``color.jpg``, ``depth.pgm``, ``pose.txt``)."""
        files: dict[int, set[str]] = {}
        for name in self.sequence.names:
            if m := FRAME_RE.match(name):
                files.setdefault(int(m.group(1)), set()).add(m.group(2))
        return dict(sorted(files.items()))

    def frame_indices(self) -> list[int]:
        """0 … the highest index with any frame file below ``m_frames.size``: frames with missing files
        are listed too (and skipped by the stages with the reason), never silently dropped. Files of
        frames at or beyond the stated count (:meth:`stray_frames`) are not frames of the scan."""
        count = self.info().num_frames
        present = [i for i in self.frame_files() if i < count]
        return list(range(max(present) + 1)) if present else []

    def stray_frames(self) -> list[int]:
        """Indices of frame files at or beyond ``m_frames.size``: no stage reads them (``check`` says so)."""
        count = self.info().num_frames
        return [i for i in self.frame_files() if i >= count]

    def pose(self, index: int) -> np.ndarray:
        """(4, 4) camera-to-world of frame ``index`` (raw camera, scan's own frame)."""
        name = f"frame-{index:06d}.pose.txt"
        return parse_pose(f"{self.sequence.path}/{name}", self.sequence.read(name).decode("ascii", "replace"))

    def frames(self) -> Iterator[Frame]:
        """Stream the frames in raw (sideways) orientation; ``frame.upright()`` rotates them."""
        info = self.info()
        for i in self.frame_indices():
            pose, fault = read_pose(i, self.pose)
            yield Frame(i, pose, info.color_camera, info.depth_camera, self.sequence, info.depth_shift,
                        sideways=True, pose_fault=fault)
