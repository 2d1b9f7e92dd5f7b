"""Farthest point sampling (numba), seeded and cascaded over resolutions."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _fps(points, k, start):
    n = points.shape[0]
    out = np.empty(k, np.int64)
    dist = np.full(n, np.inf)
    cur = start
    for i in range(k):
        out[i] = cur
        px, py, pz = points[cur, 0], points[cur, 1], points[cur, 2]
        best, arg = -1.0, 0
        for j in range(n):
            dx, dy, dz = points[j, 0] - px, points[j, 1] - py, points[j, 2] - pz
            d = dx * dx + dy * dy + dz * dz
            if d < dist[j]:
                dist[j] = d
            if dist[j] > best:  # first maximum: ties go to the lowest index
                best, arg = dist[j], j
        cur = arg
    return out


def farthest_points(points: np.ndarray, k: int, start: int) -> np.ndarray:
    """(k,) indices of (N, 3) points chosen by farthest point sampling from index ``start`` (k ≤ N)."""
    if not 0 < k <= len(points):
        raise ValueError(f"cannot pick {k} of {len(points)} points")
    return _fps(np.ascontiguousarray(points, np.float64), k, start)


def cascade(points: np.ndarray, resolutions, rng: np.random.Generator) -> dict[int, tuple[np.ndarray, bool]]:
    """Indices into ``points`` for each resolution, largest first, each sampled from the previous one.

    FPS starts at an ``rng``-drawn point. A resolution above the distinct points available keeps
    them all (in FPS order) and pads with ``rng``-drawn repeats; it is flagged padded.

    Returns: resolution → ((resolution,) int64 indices into ``points``, padded).
    """
    out = {}
    current = np.unique(np.arange(len(points)))
    for r in sorted(resolutions, reverse=True):
        distinct = np.unique(current)  # duplicates (padding) are never picked twice by FPS
        order = distinct[farthest_points(points[distinct], min(r, len(distinct)), int(rng.integers(len(distinct))))]
        pad = order[rng.integers(len(order), size=r - len(order))]
        current = np.concatenate([order, pad])
        out[r] = (current, len(pad) > 0)
    return out
