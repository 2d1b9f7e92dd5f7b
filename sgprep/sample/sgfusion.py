"""SceneGraphFusion-style outputs for a scan: ``scene_graph_fusion/inseg.ply`` + ``predictions.json``.

The layout follows SceneGraphFusion's GraphSLAM writer (docs/graphs.md): an ASCII surfel PLY
with ``x y z label nx ny nz curvature red green blue alpha quality radius`` and no faces, and
``{scan_id: {"nodes": {segment: label}, "edges": {"a_b": [predicates]}, "kfs": {}}}`` (or, with
``full_prop``, log-probabilities instead of names). Points are in the frame SceneGraphFusion
writes: a 3RScan rescan's reference frame.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from sgprep.io.files import write_text_atomic
from sgprep.io.ply import write_ply


def write_sgfusion(folder: Path, scan_id: str, points: np.ndarray, segment: np.ndarray, labels: dict[int, str],
                   edges: list[tuple[int, int, str]], full_prop: bool = False) -> None:
    """Write the two files into ``folder`` (created); ``points`` (N, 3) metres, ``segment`` (N,) ids."""
    n = len(points)
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    zeros, ones = np.zeros(n, np.float32), np.ones(n, np.float32)
    rgb = np.full(n, 128, np.uint8)
    write_ply(folder / "inseg.ply", [
        ("x", f32(points[:, 0])), ("y", f32(points[:, 1])), ("z", f32(points[:, 2])),
        ("label", np.asarray(segment, np.uint16)), ("nx", zeros), ("ny", zeros), ("nz", ones), ("curvature", zeros),
        ("red", rgb), ("green", rgb), ("blue", rgb), ("alpha", np.full(n, 255, np.uint8)), ("quality", ones),
        ("radius", np.full(n, 0.01, np.float32))], None)
    grouped: dict[str, list[str]] = {}
    for s, o, name in edges:
        grouped.setdefault(f"{s}_{o}", []).append(name)
    if full_prop:
        nodes = {str(k): {v: -0.1, "other": -2.5} for k, v in sorted(labels.items())}
        edge_out = {k: {**{n: -0.2 for n in v}, "none": -1.9} for k, v in grouped.items()}
    else:
        nodes = {str(k): v for k, v in sorted(labels.items())}
        edge_out = grouped
    write_text_atomic(folder / "predictions.json", json.dumps({scan_id: {"nodes": nodes, "edges": edge_out, "kfs": {}}}))
