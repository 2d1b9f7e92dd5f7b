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


def patch_index(height: int, width: int, rows: int, cols: int) -> np.ndarray:
    """(H, W) int32: the row-major patch number ``r·cols + c`` of every pixel."""
    r = np.searchsorted(np.round(np.arange(1, rows) * height / rows), np.arange(height), side="right")
    c = np.searchsorted(np.round(np.arange(1, cols) * width / cols), np.arange(width), side="right")
    return (r[:, None] * cols + c[None, :]).astype(np.int32)


@njit(cache=True, nogil=True)
def _stats(ids, compact, patch, n_patches, k):
    """One pass: per compact id pixel count and bbox; per (patch, compact id) pixel count."""
    h, w = ids.shape
    counts = np.zeros(k, np.int64)
    box = np.empty((k, 4), np.int64)  # x0, y0, x1, y1 (exclusive)
    box[:, 0], box[:, 1], box[:, 2], box[:, 3] = w, h, -1, -1
    hist = np.zeros((n_patches, k), np.int64)
    for y in range(h):
        for x in range(w):
            j = compact[ids[y, x]]
            counts[j] += 1
            hist[patch[y, x], j] += 1
            if x < box[j, 0]:
                box[j, 0] = x
            if x + 1 > box[j, 2]:
                box[j, 2] = x + 1
            if y < box[j, 1]:
                box[j, 1] = y
            if y + 1 > box[j, 3]:
                box[j, 3] = y + 1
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


def frame_stats(ids: np.ndarray, patch: np.ndarray, n_patches: int, rule: str = "sgprep",
                threshold: float = 0.2, area: np.ndarray | None = None) -> FrameStats:
    """Patch labels and per-object stats of an (H, W) integer id map (0 = unannotated / miss).

    Args:
        ids: (H, W) uint16/uint32 instance ids.
        patch: (H, W) int32 from :func:`patch_index` for the same size.
        rule: ``sgprep`` or ``vlsg`` (module docstring).
        threshold: minimum winning share of the patch area (strict ``>``).
        area: (P,) pixels per patch, ``bincount(patch)``; pass it to skip recomputing it per frame.
    """
    if rule not in RULES:
        raise ValueError(f"unknown patch rule '{rule}', use one of {RULES}")
    if ids.shape != patch.shape:
        raise ValueError(f"id map {ids.shape} and patch index {patch.shape} differ in shape")
    present = np.flatnonzero(np.bincount(ids.ravel()))  # ascending: column 0 is id 0 when present
    compact = np.zeros(int(present[-1]) + 1, np.int64)
    compact[present] = np.arange(len(present))
    counts, box, hist = _stats(ids, compact, patch, n_patches, len(present))
    area = np.bincount(patch.ravel(), minlength=n_patches) if area is None else area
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
    return FrameStats(labels, coverage, present[obj].astype(np.uint16), counts[obj], box[obj])
