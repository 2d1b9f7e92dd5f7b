"""The one interface every dataset offers the stages: :class:`Dataset` and :class:`Scan`.

A stage never asks which dataset it has. What differs between 3RScan and ScanNet is stated as a
fact of the dataset (:attr:`Dataset.sideways`, :attr:`Dataset.has_reference`) or answered by a
method (``scan.relationships()`` is ``None`` where relations are not annotated), and implemented
in :mod:`sgprep.datasets.rscan` and :mod:`sgprep.datasets.scannet`. ``sgprep.datasets.open_dataset``
is the only place that maps a dataset name to its reader.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Iterator, Protocol, runtime_checkable

import numpy as np

from sgprep.datasets.frames import Frame
from sgprep.errors import DataError
from sgprep.geometry.camera import Camera
from sgprep.geometry.transforms import invert_rigid

#: 3DSSG ``relationships.txt`` (41 predicates); a predicate id is its line index. The relations sgprep
#: derives for datasets without annotated ones (ScanNet) use the same ids.
PREDICATES = [
    "none", "supported by", "left", "right", "front", "behind", "close by", "inside", "bigger than",
    "smaller than", "higher than", "lower than", "same symmetry as", "same as", "attached to", "standing on",
    "lying on", "hanging on", "connected to", "leaning against", "part of", "belonging to", "build in",
    "standing in", "cover", "lying in", "hanging in", "same color", "same material", "same texture",
    "same shape", "same state", "same object type", "messier than", "cleaner than", "fuller than",
    "more closed", "more open", "brighter than", "darker than", "more comfortable than",
]


_SAFE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def safe_id(scan_id: str) -> bool:
    """A scan id is used as a folder and a file name: it must be one plain path component
    (letters, digits, ``_ . -``, no ``..``), so it can reach outside neither ``--root`` nor ``--out``."""
    return bool(_SAFE_ID.match(scan_id)) and ".." not in scan_id


def _count(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


#: a segGroup field of an annotation JSON (ScanNet's aggregation, 3RScan's semseg) → (test, its shape in words)
GROUP_FIELDS = {"id": (_count, "an integer ≥ 0"), "objectId": (_count, "an integer ≥ 0"),
                "label": (lambda v: isinstance(v, str), "a string"),
                "segments": (lambda v: isinstance(v, list) and all(map(_count, v)), "a list of integers ≥ 0")}


def checked_groups(path: Path, groups: list, required: tuple[str, ...], optional: tuple[str, ...] = ()) -> list[dict]:
    """``groups``, the segGroups of the annotation file ``path``, once each holds its ``required``
    fields (and the ``optional`` ones, where present) in their :data:`GROUP_FIELDS` shape; else a
    DataError naming the file and the group (its index in segGroups): a value outside its documented
    shape is a fault of its file, never reinterpreted (docs/reliability.md)."""
    for n, group in enumerate(groups):
        if not isinstance(group, dict):
            raise DataError(path, f"segGroups[{n}] is not an object", "re-download it")
        for name in required + tuple(f for f in optional if f in group):
            test, shape = GROUP_FIELDS[name]
            if name not in group:
                raise DataError(path, f"segGroups[{n}] has no '{name}'", "re-download it")
            if not test(group[name]):
                raise DataError(path, f"segGroups[{n}] has '{name}' {str(group[name])[:40]!r}, not {shape}",
                                "re-download it")
    return groups


class InstanceMesh(Protocol):
    """An annotated scan mesh in the scan's own frame, metres.

    Attributes:
        points: (V, 3) float64.  faces: (F, 3) int32.  colors: (V, 3) uint8 RGB.
        instance: (V,) uint16 instance id (0 = unannotated).  nyu40: (V,) NYU40 class id.
    """

    points: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    instance: np.ndarray
    nyu40: np.ndarray


class ObjectInfo(Protocol):
    """An annotated object: instance ``id``, raw ``label``, its class ids in each class system
    (0 where the dataset has none) and its ``attributes`` (category → words; empty where none)."""

    id: int
    label: str
    nyu40: int
    global_id: int
    eigen13: int
    rio27: int
    attributes: dict[str, list[str]]


@dataclass(frozen=True)
class OrientedBox:
    """An annotated oriented box, scan frame, metres: ``centroid`` (3,), ``axes`` (3, 3) unit rows,
    ``lengths`` (3,) along them."""

    centroid: np.ndarray
    axes: np.ndarray
    lengths: np.ndarray


def group_box(path: Path, group: dict, name) -> OrientedBox:
    """The ``obb`` of segGroup ``group`` (named ``name`` in messages) of the annotation file ``path``:
    ``centroid``, ``normalizedAxes`` (3×3, rows = the box axes) and ``axesLengths``; DataError when it
    is malformed or holds NaN or inf."""
    try:
        obb = group["obb"]
        box = OrientedBox(np.asarray(obb["centroid"], float).reshape(3),
                          np.asarray(obb["normalizedAxes"], float).reshape(3, 3),
                          np.asarray(obb["axesLengths"], float).reshape(3))
    except (KeyError, TypeError, ValueError) as err:
        raise DataError(path, f"segGroup {name!r} has a malformed obb ({err!r})", "re-download it") from None
    if not all(np.isfinite(a).all() for a in (box.centroid, box.axes, box.lengths)):
        raise DataError(path, f"segGroup {name!r} has an obb holding NaN or inf", "re-download it")
    return box


@dataclass(frozen=True)
class Relationship:
    """One annotated relation: ``subject`` —predicate→ ``object`` (instance ids); the predicate id
    is its line in ``relationships.txt``."""

    subject: int
    object: int
    predicate: int
    name: str


@dataclass(frozen=True)
class RigidChange:
    """An object that moved rigidly between the reference scan and a rescan.

    ``reference_to_rescan`` is the matrix stored in ``3RScan.json`` (column-major there). It maps the
    object's points **in the reference scan's frame** onto the moved object **in the rescan's own
    frame**, so it already contains the scan alignment. This is how 3RScan's own ``rio_lib`` reads
    it: ``Data::ReadRescanJson`` stores its inverse ("the transformation in the json is actually
    from reference to rescan"), and ``RIO::TransformInstance`` applies that inverse to the rescan's
    own, unaligned mesh. ``rescan_to_reference`` is that inverse: it takes the moved object's points
    in the rescan's frame back onto the object in the reference scan. The object's motion within the
    reference frame is ``to_reference @ reference_to_rescan``.
    """

    instance_reference: int
    instance_rescan: int
    symmetry: int
    reference_to_rescan: np.ndarray

    @property
    def rescan_to_reference(self) -> np.ndarray:
        return invert_rigid(self.reference_to_rescan)


@dataclass(frozen=True)
class ObjectChanges:
    """How a scan's objects differ from its reference scan's: empty for a reference scan, and for
    datasets whose scans share no instance ids."""

    rigid: tuple[RigidChange, ...] = ()
    nonrigid: frozenset[int] = frozenset()
    removed: frozenset[int] = frozenset()


@runtime_checkable
class Scan(Protocol):
    """One scan: the only way a stage reaches its files (docs/architecture.md)."""

    dataset: Dataset
    scan_id: str
    folder: Path

    @property
    def room_id(self) -> str:
        """Shared by every scan of the same room (3RScan: the reference scan id; ScanNet: sceneXXXX)."""

    @property
    def to_reference(self) -> np.ndarray | None:
        """(4, 4) this scan's frame → its reference scan's frame; None when unknown or not defined."""

    def cameras(self) -> tuple[Camera, Camera | None]:
        """(colour, depth) cameras of the frames as stored (3RScan: sideways); depth None for images
        without a depth sensor (ScanNet++'s DSLR)."""

    def frame_indices(self) -> list[int]:
        """Indices of the frames :meth:`frames` yields, from the frame listing alone (cheap)."""

    def frames(self) -> Iterator[Frame]:
        """The posed RGB-D frames, streamed in index order."""

    def mesh(self) -> InstanceMesh:
        """The annotated mesh."""

    def objects(self) -> dict[int, ObjectInfo]:
        """Annotated objects by instance id."""

    def relationships(self) -> list[Relationship] | None:
        """Annotated relations; None where the dataset annotates none (graphs derive them)."""

    def object_boxes(self) -> dict[int, OrientedBox]:
        """Annotated oriented boxes by instance id (3RScan ``semseg`` ``obb``); empty where none."""

    def axis_alignment(self) -> np.ndarray:
        """(4, 4) scan frame → gravity-aligned room axes (+Z up)."""

    def reference(self) -> Scan | None:
        """The reference scan of this scan's room (itself for a reference); None where the dataset
        has no reference scans."""

    def changes(self) -> ObjectChanges:
        """What changed between :meth:`reference` and this scan."""

    def input_files(self) -> list[Path]:
        """Every file this scan's products may be made from (its folder and the dataset-level files):
        a rerun recomputes the scan when any of them changed."""


@runtime_checkable
class Dataset(Protocol):
    """A dataset root and the facts about its layout that shape the products."""

    #: dataset name as on the command line
    name: ClassVar[str]
    #: frames are stored rotated 90° from upright (3RScan's raw sensor orientation)
    sideways: ClassVar[bool]
    #: the scans of a room are rescans of one reference scan, registered to its frame and sharing
    #: its instance ids (3RScan); otherwise they share neither (ScanNet)
    has_reference: ClassVar[bool]
    #: a room can hold several scans (3RScan's rescans, ScanNet's sceneXXXX_01 …); False: one scan a
    #: room (ScanNet++), and so no temporal products, and no rescans for its sample writer to make
    has_rescans: ClassVar[bool]
    root: Path

    def scan_ids(self) -> list[str]:
        """Every scan id, in dataset order."""

    def scan(self, scan_id: str) -> Scan:
        """The accessor of one scan; DataError for an unknown id."""

    def rooms(self) -> dict[str, list[str]]:
        """Room id → its scan ids."""

    def splits(self, scheme: str) -> dict[str, list[str]]:
        """``train``/``val``/``test`` scan ids under a split scheme (:mod:`sgprep.datasets.splits`)."""

    @property
    def predicates(self) -> list[str]:
        """Relation predicates; a predicate id is its index."""

    def attribute_words(self, scan_ids: list[str]) -> set[str]:
        """Every attribute word of the objects of these scans (empty where none are annotated)."""

    def label_nyu40(self) -> dict[str, int]:
        """Raw object label → NYU40 class id."""

    def validate(self) -> None:
        """Parse every dataset-level file; DataError for the first broken one."""

    @staticmethod
    def shared_files(root: Path) -> list[Path]:
        """The dataset-level files present under ``root``."""

    def ignored(self) -> list[Path]:
        """Entries of the root that look like scans but are not read (misnamed or unlisted folders)."""
