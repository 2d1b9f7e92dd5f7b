"""Oriented boxes of point sets."""

from __future__ import annotations

import numpy as np


def yaw_box(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gravity-aligned box of (N, 3) points (+Z up): yaw from the PCA of x, y.

    Returns: centre (3,), axes (3, 3) unit rows (the third is +Z), lengths (3,) along them.
    """
    xy = points[:, :2] - points[:, :2].mean(0)
    if len(points) >= 3 and np.linalg.matrix_rank(xy) == 2:
        _, vecs = np.linalg.eigh(xy.T @ xy)
        major = vecs[:, 1]
    else:
        major = np.array([1.0, 0.0])
    axes = np.array([[major[0], major[1], 0.0], [-major[1], major[0], 0.0], [0.0, 0.0, 1.0]])
    proj = points @ axes.T
    lo, hi = proj.min(0), proj.max(0)
    return ((lo + hi) / 2) @ axes, axes, hi - lo
