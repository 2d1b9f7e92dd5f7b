"""Rigid 4×4 transforms: reading 3RScan's column-major matrices, validating, inverting, applying.

Every matrix is (4, 4) float64 in metres; ``transform_points(M, p)`` maps column vectors, ``M @ [p, 1]``.
"""

from __future__ import annotations

import numpy as np


def matrix_from_column_major(values) -> np.ndarray:
    """16 numbers stored column-major (Eigen order, as in ``3RScan.json``) → (4, 4) float64."""
    flat = np.asarray(values, dtype=np.float64)
    if flat.shape != (16,):
        raise ValueError(f"expected 16 numbers, got shape {flat.shape}")
    return flat.reshape(4, 4).T.copy()


def to_column_major(matrix: np.ndarray) -> list[float]:
    """(4, 4) → the 16 column-major numbers ``3RScan.json`` stores."""
    return [float(x) for x in np.asarray(matrix, dtype=np.float64).T.reshape(16)]


def rigid_problem(matrix: np.ndarray, tol: float = 1e-3) -> str | None:
    """Why a (4, 4) matrix is not a rigid transform, or ``None`` when it is.

    Checks finiteness, the last row ``[0, 0, 0, 1]``, ``RᵀR = I`` and ``det R = +1`` within ``tol``.
    """
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4):
        return f"has shape {m.shape}, expected (4, 4)"
    if not np.isfinite(m).all():
        return "contains NaN or inf"
    if np.abs(m[3] - [0.0, 0.0, 0.0, 1.0]).max() > tol:
        return f"last row is {m[3].round(4).tolist()}, expected [0, 0, 0, 1] (row/column-major mix-up?)"
    r = m[:3, :3]
    if np.abs(r.T @ r - np.eye(3)).max() > tol:
        return "rotation part is not orthonormal (scaled or sheared)"
    if np.linalg.det(r) < 0:
        return "rotation part is a reflection (det < 0)"
    return None


def invert_rigid(matrix: np.ndarray) -> np.ndarray:
    """Exact inverse of a rigid (4, 4) transform: ``[Rᵀ, −Rᵀt]``."""
    m = np.asarray(matrix, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = m[:3, :3].T
    out[:3, 3] = -m[:3, :3].T @ m[:3, 3]
    return out


def transform_points(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to (N, 3) points; returns (N, 3) float64."""
    m = np.asarray(matrix, dtype=np.float64)
    return np.asarray(points, dtype=np.float64) @ m[:3, :3].T + m[:3, 3]
