"""Per-frame products of an instance-id map: per-patch labels and per-object pixel statistics.

Two patch rules (``docs/products.md`` justifies them):

* ``vlsg`` — SceneGraphLoc's original rule, exactly: the mode over **all** pixels of the patch,
  background 0 included, ties to the smallest id; the patch gets that id only if its count is
  ``> threshold · area``, else 0.
* ``sgprep`` (default) — the mode over **labelled** pixels only (ties to the smallest id), kept if
  its count is ``> threshold · area``, else 0. Background no longer outvotes an object that covers
  up to half the patch, and the threshold still refuses a label to a sliver.

Patch (r, c) spans rows ``round(r·H/rows) … round((r+1)·H/rows)`` and columns likewise (60×60 px
for 16×9 over 960×540), in the image orientation the map is in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

RULES = ("sgprep", "vlsg")


def patch_edges(size: int, parts: int) -> np.ndarray:
    """(parts + 1,) int64 pixel boundaries ``round(k·size/parts)`` of ``parts`` patches over ``size`` px."""
    return np.round(np.arange(parts + 1) * size / parts).astype(np.int64)


def patch_index(height: int, width: int, rows: int, cols: int) -> np.ndarray:
    """(H, W) int32: the row-major patch number ``r·cols + c`` of every pixel."""
    r = np.searchsorted(patch_edges(height, rows)[1:-1], np.arange(height), side="right")
    c = np.searchsorted(patch_edges(width, cols)[1:-1], np.arange(width), side="right")
    return (r[:, None] * cols + c[None, :]).astype(np.int32)


@njit(cache=True, nogil=True)
def _stats(labels, row_edges, col_edges, k):
    """One pass over an (H, W) map of labels in [0, k): per label pixel count and bbox; per (patch,
    label) pixel count. Pixels are taken as runs of one label within a patch row, not one by one."""
    rows, cols = len(row_edges) - 1, len(col_edges) - 1
    counts = np.zeros(k, np.int64)
    box = np.empty((k, 4), np.int64)  # x0, y0, x1, y1 (exclusive)
    box[:, 0], box[:, 1], box[:, 2], box[:, 3] = labels.shape[1], labels.shape[0], -1, -1
    hist = np.zeros((rows * cols, k), np.int64)
    for r in range(rows):
        for y in range(row_edges[r], row_edges[r + 1]):
            for c in range(cols):
                x, end = col_edges[c], col_edges[c + 1]
                while x < end:
                    j, start = labels[y, x], x
                    x += 1
                    while x < end and labels[y, x] == j:
                        x += 1
                    counts[j] += x - start
                    hist[r * cols + c, j] += x - start
                    box[j, 0], box[j, 2] = min(box[j, 0], start), max(box[j, 2], x)
                    box[j, 1], box[j, 3] = min(box[j, 1], y), max(box[j, 3], y + 1)
    return counts, box, hist


@dataclass(frozen=True)
class FrameStats:
    """What one id map yields.

    Attributes:
        labels: (P,) uint16 patch labels, row-major over the grid.
        coverage: (P,) float32 fraction of the patch's pixels that carry its label (for 0: unlabelled ones).
        object_ids: (N,) uint16 ids visible in the frame (0 excluded), ascending.
        pixels: (N,) int64 pixels of each.  boxes: (N, 4) int64 x0, y0, x1, y1 (exclusive).
    """

    labels: np.ndarray
    coverage: np.ndarray
    object_ids: np.ndarray
    pixels: np.ndarray
    boxes: np.ndarray


def frame_stats(ids: np.ndarray, rows: int, cols: int, rule: str = "sgprep", threshold: float = 0.2,
                values: np.ndarray | None = None) -> FrameStats:
    """Patch labels and per-object stats of an (H, W) id map (id 0 = unannotated / miss).

    Args:
        ids: (H, W) uint16/uint32 instance ids; or, with ``values``, int32 indices into ``values``.
        rows, cols: the patch grid (:func:`patch_edges`).
        rule: ``sgprep`` or ``vlsg`` (module docstring).
        threshold: minimum winning share of the patch area (strict ``>``).
        values: (K,) ascending ids with ``values[0] == 0``, when ``ids`` is a label map (as the
            projector renders it: labels are what the rasterizer writes).
    """
    if rule not in RULES:
        raise ValueError(f"unknown patch rule '{rule}', use one of {RULES}")
    if values is None:  # compact the ids: one label per id present
        values = np.flatnonzero(np.bincount(ids.ravel(), minlength=1))
        values = values if values[0] == 0 else np.append(0, values)
        compact = np.zeros(int(values[-1]) + 1, np.int32)
        compact[values] = np.arange(len(values))
        ids = compact[ids]
    row_edges, col_edges = patch_edges(ids.shape[0], rows), patch_edges(ids.shape[1], cols)
    counts, box, hist = _stats(ids, row_edges, col_edges, len(values))
    area = np.outer(np.diff(row_edges), np.diff(col_edges)).ravel()
    n_patches = rows * cols
    seen = np.flatnonzero(counts)  # ascending: column 0 is id 0 when present
    present, hist = values[seen], hist[:, seen]
    votes = hist.copy()
    if rule == "sgprep" and present[0] == 0:
        votes[:, 0] = -1  # background never wins; a patch with no labelled pixel falls to 0 below
    j = votes.argmax(1)  # first maximum = smallest id
    best = hist[np.arange(n_patches), j]
    keep = (best > threshold * area) & (votes[np.arange(n_patches), j] >= 0)
    labels = np.where(keep, present[j], 0).astype(np.uint16)
    zero_share = hist[:, 0] if present[0] == 0 else np.zeros(n_patches, np.int64)
    coverage = (np.where(keep, best, zero_share) / area).astype(np.float32)
    obj = present > 0
    return FrameStats(labels, coverage, present[obj].astype(np.uint16), counts[seen][obj], box[seen][obj])
