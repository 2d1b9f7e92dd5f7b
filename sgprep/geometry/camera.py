"""The pinhole camera and every orientation convention the stages share (docs/conventions.md).

* **Pose** = 4×4 camera-to-world, metres, OpenCV camera axes (+x right, +y down, +z forward).
* **Pixel centres** sit at integer coordinates of ``K``: pixel (u, v) (column, row) is the point
  ``K @ [X/Z, Y/Z, 1] = (u, v)``. Resizing an image by ``s`` therefore maps ``c → (c + 0.5)·s − 0.5``,
  which is how the real 3RScan/ScanNet depth intrinsics relate to the colour ones.
* **3RScan upright view** = the raw (sideways) image rotated 90° clockwise. A raw W×H image becomes
  H×W; raw pixel (u, v) lands on (H − 1 − v, u). The camera (:meth:`Camera.rotated_cw`), the pose
  (:data:`RAW_TO_UPRIGHT`), the image (:func:`rotate_image_cw`) and boxes (:func:`upright_boxes`)
  all turn by this one rule, here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Turns a raw 3RScan pose upright: ``pose_up = pose_raw @ RAW_TO_UPRIGHT``. Upright camera axes are
#: x' = −y_raw, y' = x_raw, z' = z_raw; for camera-frame points, ``X_raw = RAW_TO_UPRIGHT @ X_up``.
RAW_TO_UPRIGHT = np.array(
    [[0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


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

    def rays(self, u: np.ndarray | None = None, v: np.ndarray | None = None) -> np.ndarray:
        """(N, 3) camera-frame ray directions ``K⁻¹ (u, v, 1)`` (z = 1) through (N,) pixel coordinates,
        integers at pixel centres; without ``u``, ``v``: through every pixel centre, row-major (N = H·W)."""
        if u is None:
            v, u = (g.ravel() for g in np.mgrid[0:self.height, 0:self.width])
        return np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones(len(u))], 1)

    def rotated_cw(self) -> Camera:
        """The camera of the image rotated 90° clockwise (``fx'=fy, fy'=fx, cx'=H−1−cy, cy'=cx``)."""
        k = np.array(
            [[self.fy, 0.0, self.height - 1 - self.cy], [0.0, self.fx, self.cx], [0.0, 0.0, 1.0]]
        )
        return Camera(k, self.height, self.width)


def camera_problem(camera: Camera) -> str | None:
    """Why a camera cannot project (an empty image, non-finite or non-positive focal lengths), or None."""
    if camera.width < 1 or camera.height < 1:
        return f"has an image size of {camera.width}×{camera.height}"
    if not np.isfinite(camera.K).all() or camera.fx <= 0 or camera.fy <= 0:
        return f"has unusable intrinsics (fx = {camera.fx}, fy = {camera.fy})"
    return None


def rotate_image_cw(image: np.ndarray) -> np.ndarray:
    """(H, W, …) image → (W, H, …) rotated 90° clockwise, contiguous: raw (u, v) lands on (H−1−v, u)."""
    return np.ascontiguousarray(np.rot90(image, -1))


def upright_boxes(boxes: np.ndarray, raw_height: int) -> np.ndarray:
    """Boxes (…, 4) ``x0, y0, x1, y1`` (exclusive) of a raw sideways image → the upright image's boxes.

    Raw pixel (u, v) lands on (H−1−v, u), so ``x0' = H − y1, x1' = H − y0, y0' = x0, y1' = x1``.
    """
    b = np.asarray(boxes)
    return np.stack([raw_height - b[..., 3], b[..., 0], raw_height - b[..., 1], b[..., 2]], -1)
