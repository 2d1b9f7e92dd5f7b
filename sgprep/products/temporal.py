"""Temporal correspondences: how each scan's objects relate to the other scans of its room.

Needs no projection, only annotations. Where the scans of a room are rescans of one reference
scan with shared instance ids (3RScan), every object gets a change class against the reference:

* ``removed`` — listed as removed, or absent from this scan's mesh;
* ``new`` — in this scan but not in the reference;
* ``rigid`` (with ``rescan_to_reference`` and ``symmetry``) or ``nonrigid`` — listed as such;
* ``unchanged`` — otherwise, and for every object of a reference scan;
* ``absent`` — an object of a reference scan's ``objects.json`` with no vertex in its mesh (an
  annotation without geometry: never ``unchanged``).

Elsewhere (ScanNet) a scan's row names its room and the room's scans.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pyarrow as pa

from sgprep.datasets.base import Scan


def correspondences(scan: Scan, reference: Scan | None, in_scan: set[int], reference_ids: set[int] | None,
                    schema: pa.Schema) -> pa.Table:
    """The ``correspondences`` table of one scan.

    Args:
        reference: ``scan.reference()``; None where the dataset has no reference scans.
        in_scan: instance ids present in the scan's mesh (0 excluded).
        reference_ids: instance ids of the reference scan's objects (with ``reference``).
    """
    if reference is None:
        room = scan.dataset.rooms()[scan.room_id]
        return pa.table({"scan_id": [scan.scan_id], "room_id": [scan.room_id], "room_scans": [room]}, schema)
    reference_id = reference.scan_id
    is_reference = reference_id == scan.scan_id
    changes = scan.changes()
    rigid = {r.instance_rescan: r for r in changes.rigid}
    renamed = renames(changes)
    # a reference object present in this scan under another id is that row, not a removed one
    elsewhere = {renamed[i] for i in in_scan if i in renamed} - in_scan
    rows = defaultdict(list)
    for oid in sorted(in_scan | (reference_ids - elsewhere)):
        ref_oid = renamed.get(oid, oid) if oid in in_scan else oid
        rows["object_id"].append(oid)
        rows["reference_object_id"].append(ref_oid if ref_oid in reference_ids else None)
        rows["change"].append(_change(oid, ref_oid, is_reference, in_scan, reference_ids, changes, rigid))
        rows["in_reference"].append(ref_oid in reference_ids)
        rows["in_scan"].append(oid in in_scan)
        rows["rescan_to_reference"].append(rigid[oid].rescan_to_reference.reshape(-1).tolist() if oid in rigid else None)
        rows["symmetry"].append(rigid[oid].symmetry if oid in rigid else None)
    k = len(rows["object_id"])
    return pa.table({"scan_id": [scan.scan_id] * k, "reference_id": [reference_id] * k, **rows}, schema)


def _change(oid: int, ref_oid: int, is_reference: bool, in_scan: set, reference_ids: set, changes, rigid) -> str:
    if is_reference:
        return "unchanged" if oid in in_scan else "absent"
    if ref_oid in changes.removed or oid not in in_scan:
        return "removed"
    if ref_oid not in reference_ids:
        return "new"
    if oid in rigid:
        return "rigid"
    return "nonrigid" if ref_oid in changes.nonrigid else "unchanged"


def renames(changes) -> dict[int, int]:
    """Rescan instance id → reference instance id, where ``3RScan.json`` gives a moved object another id."""
    return {r.instance_rescan: r.instance_reference for r in changes.rigid if r.instance_rescan != r.instance_reference}


def labels_in_reference(labels: np.ndarray, reference_ids: set[int], renamed: dict[int, int]) -> np.ndarray:
    """Patch labels against the reference scan's objects: renamed objects take their reference id
    (:func:`renames`), objects the reference lacks (new ones) become 0.

    The temporal loss needs a rescan's patches in terms of the reference's nodes.
    """
    mapped = labels.copy()
    for rescan_id, reference_id in renamed.items():
        mapped[labels == rescan_id] = reference_id
    return np.where(np.isin(mapped, sorted(reference_ids)), mapped, 0).astype(labels.dtype)
