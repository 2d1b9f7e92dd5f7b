"""Per-object top-K frames and multi-level crop boxes (SceneGraphLoc's object image views), and
the ``object_views`` table built from them.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from sgprep.config import ProjectConfig
from sgprep.geometry.camera import Camera, upright_boxes


def top_k(object_ids: np.ndarray, frame_idx: np.ndarray, pixels: np.ndarray, visibility: np.ndarray, k: int,
          min_pixels: int = 1, min_visibility: float = 0.0) -> dict[int, np.ndarray]:
    """Best ``k`` sightings of every object: most visible pixels first, ties to the earlier frame.

    Args: parallel (N,) arrays of ``frame_objects`` rows (one per object and frame).
    Returns: object id → row indices into the inputs, best first (objects with no row left are absent).
    """
    keep = (pixels >= min_pixels) & (visibility >= min_visibility)
    rows = np.flatnonzero(keep)
    # lexsort: last key is primary → object, then pixels descending, then frame ascending
    order = rows[np.lexsort((frame_idx[rows], -pixels[rows], object_ids[rows]))]
    out: dict[int, np.ndarray] = {}
    if len(order):
        obj = object_ids[order]
        starts = np.flatnonzero(np.r_[True, obj[1:] != obj[:-1]])
        for s, e in zip(starts, np.r_[starts[1:], len(order)]):
            out[int(obj[s])] = order[s:min(e, s + k)]
    return out


def crop_boxes(box: np.ndarray, width: int, height: int, levels: int = 3, expansion: float = 0.2) -> np.ndarray:
    """(levels, 4) int boxes ``x0, y0, x1, y1`` (exclusive) around a tight (4,) box.

    Level ``l`` grows each side by ``int(w·expansion)·l`` horizontally and ``int(h·expansion)·l``
    vertically (SceneGraphLoc's rule; level 0 is the tight box), clamped to the image.
    """
    x0, y0, x1, y1 = (int(v) for v in box)
    dx, dy = int((x1 - x0) * expansion), int((y1 - y0) * expansion)
    lv = np.arange(levels)
    out = np.stack([x0 - dx * lv, y0 - dy * lv, x1 + dx * lv, y1 + dy * lv], 1)
    return np.clip(out, 0, [width, height, width, height])


def object_views(scan_id: str, frame_objects: dict[str, np.ndarray], camera: Camera, p: ProjectConfig,
                 sideways: bool, schema: pa.Schema) -> pa.Table:
    """The ``object_views`` table: per object, its top-K views with their crops.

    Args:
        frame_objects: the scan's ``frame_objects`` columns as parallel arrays (``bbox`` (N, 4)).
        camera: the camera the boxes refer to.  sideways: also give the boxes in the upright image.
    """
    vis = np.nan_to_num(frame_objects["visibility"], nan=0.0)  # unknown (too small at the reduced scale) = 0
    best = top_k(frame_objects["object_id"], frame_objects["frame_idx"], frame_objects["pixels"], vis, p.top_k,
                 p.min_pixels, p.min_visibility)
    rows_views = [[_view(frame_objects, r, camera, p, sideways) for r in best[oid]] for oid in sorted(best)]
    return pa.table({"scan_id": [scan_id] * len(best), "object_id": pa.array(sorted(best), pa.uint16()),
                     "views": pa.array(rows_views, schema.field("views").type)}, schema)


def _view(frame_objects: dict[str, np.ndarray], row: int, camera: Camera, p: ProjectConfig, sideways: bool) -> dict:
    crops = crop_boxes(frame_objects["bbox"][row], camera.width, camera.height, p.crop_levels, p.crop_expansion)
    upright = upright_boxes(crops, camera.height) if sideways else crops
    visibility = frame_objects["visibility"][row]
    return {"frame_idx": int(frame_objects["frame_idx"][row]), "pixels": int(frame_objects["pixels"][row]),
            "visibility": None if np.isnan(visibility) else float(visibility),
            "crops": crops.tolist(), "crops_upright": upright.tolist()}
