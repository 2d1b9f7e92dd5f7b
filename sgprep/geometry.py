"""Cameras, rigid transforms and the orientation conventions every stage shares.

Conventions (stated once here and in docs/conventions.md):

* **Pose** = 4×4 camera-to-world, metres, OpenCV camera axes (+x right, +y down, +z forward).
* **Pixel centres** sit at integer coordinates of ``K``: pixel (u, v) (column, row) is the point
  ``K @ [X/Z, Y/Z, 1] = (u, v)``. Resizing an image by ``s`` therefore maps ``c → (c + 0.5)·s − 0.5``,
  which is how the real 3RScan/ScanNet depth intrinsics relate to the colour ones.
* **3RScan upright view** = the raw (sideways) image rotated 90° clockwise. A raw W×H image becomes
  H×W; raw pixel (u, v) lands on (H − 1 − v, u).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Camera-axis change from the upright camera to the raw 3RScan camera: ``X_raw = UPRIGHT_TO_RAW @ X_up``.
#: Upright axes are x' = −y_raw, y' = x_raw, z' = z_raw, so ``pose_up = pose_raw @ RAW_TO_UPRIGHT``.
RAW_TO_UPRIGHT = np.array(
    [[0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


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


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: (3, 3) intrinsics ``K`` in pixels and the image size it refers to."""

    K: np.ndarray
    width: int
    height: int

    def __post_init__(self):
        k = np.asarray(self.K, dtype=np.float64)
        if k.shape == (4, 4):
            k = k[:3, :3]
        if k.shape != (3, 3):
            raise ValueError(f"intrinsics must be (3, 3) or (4, 4), got {k.shape}")
        object.__setattr__(self, "K", k)

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    def scaled(self, width: int, height: int) -> Camera:
        """The same camera for the image resized to ``width × height`` (scaled about pixel centres)."""
        sx, sy = width / self.width, height / self.height
        k = self.K.copy()
        k[0, 0] *= sx
        k[1, 1] *= sy
        k[0, 2] = (self.K[0, 2] + 0.5) * sx - 0.5
        k[1, 2] = (self.K[1, 2] + 0.5) * sy - 0.5
        return Camera(k, width, height)

    def rotated_cw(self) -> Camera:
        """The camera of the image rotated 90° clockwise (``fx'=fy, fy'=fx, cx'=H−1−cy, cy'=cx``)."""
        k = np.array(
            [[self.fy, 0.0, self.height - 1 - self.cy], [0.0, self.fx, self.cx], [0.0, 0.0, 1.0]]
        )
        return Camera(k, self.height, self.width)
