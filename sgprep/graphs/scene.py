"""What a scene graph is built from, whatever the source: labelled points, object records, edges,
and the frames they relate to. :func:`annotated_scene` reads a dataset's own annotation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sgprep.datasets.base import Scan


@dataclass
class Scene:
    """The inputs of one scan's graph.

    Attributes:
        points: (V, 3) float64 points in the scan's own frame.
        instance: (V,) object (or segment) id of each point; 0 = none.
        records: id → object record with ``label`` and ``nyu40`` (and, where annotated, 3RScan's
            other class ids and ``attributes``).
        edges: ``[(subject, object, predicate id, predicate)]``; None = derive them geometrically.
        obbs: id → annotated oriented box (3RScan ``semseg`` ``obb``).
        to_ref: (4, 4) scan → reference frame, or None.
        align: (4, 4) scan → gravity-aligned room axes.
    """

    points: np.ndarray
    instance: np.ndarray
    records: dict
    edges: list | None
    obbs: dict
    to_ref: np.ndarray | None
    align: np.ndarray


def annotated_scene(scan: Scan, report: dict) -> Scene:
    """The scan's annotated mesh, objects, relationships and boxes; ``report["no_relationships"]``
    says when a dataset that annotates relationships has none for this scan."""
    mesh = scan.mesh()
    relationships = scan.relationships()
    edges = None
    if relationships is not None:
        edges = [(r.subject, r.object, r.predicate, r.name) for r in relationships]
        report["no_relationships"] = not edges
    obbs = scan.object_boxes()
    return Scene(mesh.points, mesh.instance, scan.objects(), edges, obbs, scan.to_reference, scan.axis_alignment())
