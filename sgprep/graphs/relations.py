"""Geometric relations between objects, for datasets without annotated ones (ScanNet).

Works on axis-aligned boxes in a gravity-aligned, room-axis-aligned frame (+Z up; ScanNet:
after ``axisAlignment``). Predicates use the 3DSSG ids of ``relationships.txt``:

* ``standing on`` (15): A's bottom is within ``contact`` of B's top, A's footprint centre lies on
  B's footprint, and B is the highest such support (floor included; walls and ceilings never).
* ``higher than`` (10) / ``lower than`` (11): A stands on furniture B → A higher than B, B lower than A.
* ``attached to`` (14): A is within ``contact`` of a wall, overlaps it vertically and is thin
  (< 0.15 m) across it — doors, windows, pictures; furniture merely standing near a wall is not.
* ``close by`` (6): two objects (no structure) whose footprints are less than ``close_by`` apart
  and neither supports the other; one edge per pair, from the smaller id to the larger.
"""

from __future__ import annotations

import numpy as np

from sgprep.datasets.base import PREDICATES

STRUCTURE = {"wall", "floor", "ceiling"}
PREDICATE_IDS = {name: PREDICATES.index(name) for name in ("close by", "higher than", "lower than", "attached to",
                                                            "standing on")}
_THIN = 0.15


def extract(boxes: dict[int, tuple[np.ndarray, np.ndarray]], labels: dict[int, str], close_by: float = 0.5,
            contact: float = 0.05) -> list[tuple[int, int, int, str]]:
    """``[subject, object, predicate id, predicate]`` for objects given as ``id → (min (3,), max (3,))``."""
    ids = sorted(boxes)
    kind = {i: labels[i] if labels[i] in STRUCTURE else "object" for i in ids}
    out = []
    support = {}
    for a in ids:
        if kind[a] != "object":
            continue
        lo, hi = boxes[a]
        centre = (lo[:2] + hi[:2]) / 2
        best = None
        for b in ids:
            if b == a or kind[b] in ("wall", "ceiling"):
                continue
            blo, bhi = boxes[b]
            on_top = abs(lo[2] - bhi[2]) <= contact and (blo[:2] - 1e-6 <= centre).all() and (centre <= bhi[:2] + 1e-6).all()
            if on_top and (best is None or bhi[2] > boxes[best][1][2]):
                best = b
        if best is not None:
            support[a] = best
            out.append((a, best, PREDICATE_IDS["standing on"], "standing on"))
            if kind[best] == "object":
                out.append((a, best, PREDICATE_IDS["higher than"], "higher than"))
                out.append((best, a, PREDICATE_IDS["lower than"], "lower than"))
        for w in ids:
            if kind[w] != "wall":
                continue
            wlo, whi = boxes[w]
            gap = np.maximum(0.0, np.maximum(wlo - hi, lo - whi))
            if gap.max() > contact or min(hi[2], whi[2]) - max(lo[2], wlo[2]) <= 0:
                continue
            across = int(np.argmin(whi[:2] - wlo[:2]))  # the wall's thin horizontal axis
            if hi[across] - lo[across] < _THIN:
                out.append((a, w, PREDICATE_IDS["attached to"], "attached to"))
    objects = [i for i in ids if kind[i] == "object"]
    for k, a in enumerate(objects):
        for b in objects[k + 1:]:
            if support.get(a) == b or support.get(b) == a:
                continue
            (alo, ahi), (blo, bhi) = boxes[a], boxes[b]
            gap = np.maximum(0.0, np.maximum(blo[:2] - ahi[:2], alo[:2] - bhi[:2])).max()
            if gap < close_by:
                out.append((a, b, PREDICATE_IDS["close by"], "close by"))
    return sorted(out)
