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


def distinct_positions(points: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """The indices of ``idx`` that hold distinct positions of (N, 3) ``points``: of points at the same
    position (a mesh's duplicated vertices), the lowest index stands for them all; ascending."""
    idx = np.unique(idx)
    _, first = np.unique(points[idx], axis=0, return_index=True)
    return idx[np.sort(first)]


def cascade(points: np.ndarray, resolutions, rng: np.random.Generator) -> dict[int, tuple[np.ndarray, bool]]:
    """Indices into ``points`` for each resolution, largest first, each sampled from the previous one.

    FPS runs over distinct *positions* and starts at an ``rng``-drawn one. A resolution above the
    distinct positions available keeps them all (in FPS order) and pads with ``rng``-drawn repeats;
    it is flagged padded. (FPS over indices would re-pick a duplicated vertex at distance 0 once
    the distinct positions ran out, repeating a point without saying so.)

    Returns: resolution → ((resolution,) int64 indices into ``points``, padded).
    """
    out = {}
    current = np.arange(len(points))
    for r in sorted(resolutions, reverse=True):
        distinct = distinct_positions(points, current)
        order = distinct[farthest_points(points[distinct], min(r, len(distinct)), int(rng.integers(len(distinct))))]
        pad = order[rng.integers(len(order), size=r - len(order))]
        current = np.concatenate([order, pad])
        out[r] = (current, len(pad) > 0)
    return out
