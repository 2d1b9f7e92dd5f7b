"""SceneGraphFusion predictions as a graph source (``graphs.source: sgfusion``).

Reads ``<scan folder>/scene_graph_fusion/{inseg.ply, predictions.json}``: surfels labelled by
segment, predicted node labels and edge predicates, in the default format or ``full_prop``
(log-probabilities). SceneGraphFusion writes 3RScan rescans in their reference scan's frame (it
applies the ``3RScan.json`` transform); sgprep moves them back so that every table keeps its frame
convention.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sgprep.datasets.base import Scan
from sgprep.errors import DataError
from sgprep.geometry.transforms import transform_points
from sgprep.graphs.scene import Scene
from sgprep.io.ply import read_ply
from sgprep.io.text import load_json

SGF_FOLDER = "scene_graph_fusion"
EDGE_PROBABILITY = 0.5  # full_prop: a predicate is kept from this probability


@dataclass(frozen=True)
class PredictedObject:
    """A predicted node: its most likely label and that label's NYU40 class (no other class ids, no
    attributes)."""

    label: str
    nyu40: int
    global_id: int = 0
    eigen13: int = 0
    rio27: int = 0
    attributes: dict[str, list[str]] = field(default_factory=dict)


def sgfusion_scene(scan: Scan, vocab: dict) -> Scene:
    """The scan's SceneGraphFusion prediction, in the scan's own frame."""
    folder = scan.folder / SGF_FOLDER
    ply = read_ply(folder / "inseg.ply")
    if "label" not in ply.vertex:
        raise DataError(folder / "inseg.ply", "has no 'label' (segment id) property", "use SceneGraphFusion's inseg.ply")
    pred = load_json(folder / "predictions.json")
    entry = pred.get(scan.scan_id) or (next(iter(pred.values())) if len(pred) == 1 else None)
    if entry is None:
        raise DataError(folder / "predictions.json", f"has no entry for scan {scan.scan_id}", "rerun SceneGraphFusion")
    nyu = scan.dataset.label_nyu40()
    records = {}
    for key, value in entry["nodes"].items():
        label = _most_likely(value)
        records[int(key)] = PredictedObject(label, nyu.get(label, 0))
    points, to_ref = ply.points, scan.to_reference
    if to_ref is not None:
        points = transform_points(np.linalg.inv(to_ref), points)
    return Scene(points, ply.vertex["label"].astype(np.int64), records, _edges(entry, vocab), {}, to_ref,
                 scan.axis_alignment())


def _most_likely(value):
    """A node label as stored, or the most likely one of ``full_prop``'s {label: log-probability}."""
    return max(value, key=value.get) if isinstance(value, dict) else value


def _edges(entry: dict, vocab: dict) -> list[tuple]:
    index = {name: i for i, name in enumerate(vocab["predicates"])}
    edges = []
    for key, value in entry["edges"].items():
        s, o = (int(x) for x in key.split("_"))
        names = [n for n, lp in value.items() if lp >= np.log(EDGE_PROBABILITY)] if isinstance(value, dict) \
            else list(value)
        edges += [(s, o, index.get(n, len(index)), n) for n in names if n != "none"]
    return sorted(edges)
