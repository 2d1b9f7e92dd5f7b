"""Per-object top-K frames and multi-level crop boxes (SceneGraphLoc's object image views)."""

from __future__ import annotations

import numpy as np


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


def upright_boxes(boxes: np.ndarray, raw_height: int) -> np.ndarray:
    """Boxes (…, 4) of a raw sideways image → the upright (90° clockwise) image's boxes.

    Raw pixel (u, v) lands on (H−1−v, u), so ``x0' = H − y1, x1' = H − y0, y0' = x0, y1' = x1``.
    """
    b = np.asarray(boxes)
    return np.stack([raw_height - b[..., 3], b[..., 0], raw_height - b[..., 1], b[..., 2]], -1)
