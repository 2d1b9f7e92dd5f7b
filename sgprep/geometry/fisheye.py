"""The Kannala–Brandt fisheye camera (COLMAP's ``OPENCV_FISHEYE``: ScanNet++'s DSLR) and its
undistortion to a pinhole camera, the way the ScanNet++ toolbox's ``dslr/undistort.py`` does it.

Model: a camera-frame point at angle θ from the optical axis and azimuth φ lands at
``r(θ) = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸)`` focal lengths from the principal point,
``u = fx r cos φ + cx``, ``v = fy r sin φ + cy``, pixel centres at integers (docs/conventions.md).

Undistortion keeps the image size, takes the focal length OpenCV's
``estimateNewCameraMatrixForUndistortRectify(balance=0)`` chooses (no black border) and the image
centre as principal point, and samples the fisheye image bilinearly (``INTER_LINEAR``,
``BORDER_REFLECT_101``), as the toolbox does. Two half pixels differ, and both are the toolbox's
(docs/datasets.md, ScanNet++): it hands OpenCV COLMAP's ``cx, cy``, whose pixel centres sit at .5, and
puts the new principal point at ``W/2, H/2`` in OpenCV's integer-centred pixels; here the fisheye's
principal point is COLMAP's less ½ px and the new one is the image centre ``((W−1)/2, (H−1)/2)``,
which is also what the toolbox's ``transforms_undistorted.json`` states (``cx = W/2`` in nerfstudio's
.5-centred pixels).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sgprep.geometry.camera import Camera

#: Newton steps inverting r(θ): from θ = r the error shrinks quadratically; 12 reach float64 rounding
#: for every lens the model fits (|k1| < 0.5).
_NEWTON_STEPS = 12


@dataclass(frozen=True)
class Fisheye:
    """A Kannala–Brandt fisheye: (3, 3) ``K`` in pixels (centres at integers), the image size, and
    ``k`` = (k1, k2, k3, k4)."""

    K: np.ndarray
    width: int
    height: int
    k: tuple[float, float, float, float]

    def __post_init__(self):
        k = np.asarray(self.K, dtype=np.float64)
        if k.shape != (3, 3):
            raise ValueError(f"intrinsics must be (3, 3), got {k.shape}")
        if len(self.k) != 4:
            raise ValueError(f"a Kannala–Brandt fisheye has 4 coefficients, got {len(self.k)}")
        object.__setattr__(self, "K", k)
        object.__setattr__(self, "k", tuple(float(c) for c in self.k))

    def radius(self, theta: np.ndarray) -> np.ndarray:
        """(N,) distance from the principal point, in focal lengths, of rays at (N,) angles θ (radians)."""
        t2 = theta * theta
        k1, k2, k3, k4 = self.k
        return theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    def rays(self) -> np.ndarray:
        """(H·W, 3) camera-frame directions (z = 1) through every pixel centre, row-major: r(θ) inverted
        by Newton's method. ValueError if a pixel lies at 90° or more from the axis (no z = 1 ray)."""
        v, u = (g.ravel().astype(np.float64) for g in np.mgrid[0:self.height, 0:self.width])
        x, y = (u - self.K[0, 2]) / self.K[0, 0], (v - self.K[1, 2]) / self.K[1, 1]
        r = np.hypot(x, y)
        theta = r.copy()
        k1, k2, k3, k4 = self.k
        for _ in range(_NEWTON_STEPS):
            t2 = theta * theta
            slope = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
            theta -= (self.radius(theta) - r) / slope
        if not np.isfinite(theta).all() or theta.max(initial=0) >= np.pi / 2:
            raise ValueError(f"the fisheye's image reaches {np.degrees(np.nanmax(theta)):.0f}° from its axis: "
                             "such pixels have no ray in front of the camera")
        scale = np.divide(np.tan(theta), r, out=np.ones_like(r), where=r > 0)
        return np.stack([x * scale, y * scale, np.ones_like(r)], 1)

    def undistortion(self) -> Undistortion:
        """The pinhole camera and remap tables of the toolbox's undistortion (module docs)."""
        import cv2

        d = np.array(self.k, np.float64).reshape(4, 1)
        size = (self.width, self.height)
        new = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(self.K, d, size, np.eye(3), balance=0.0)
        new = np.array([[new[0, 0], 0, (self.width - 1) / 2], [0, new[1, 1], (self.height - 1) / 2], [0, 0, 1.0]])
        map_x, map_y = cv2.fisheye.initUndistortRectifyMap(self.K, d, np.eye(3), new, size, cv2.CV_32FC1)
        return Undistortion(Camera(new, self.width, self.height), map_x, map_y)


@dataclass(frozen=True)
class Undistortion:
    """A fisheye image resampled onto ``camera`` (pinhole, same size): pixel (u, v) of the result is
    the fisheye image at (``map_x[v, u]``, ``map_y[v, u]``), two (H, W) float32 tables."""

    camera: Camera
    map_x: np.ndarray
    map_y: np.ndarray

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """(H, W, …) fisheye image → (H, W, …) undistorted, bilinear, border reflected (the toolbox's)."""
        import cv2

        if image.shape[:2] != self.map_x.shape:
            raise ValueError(f"image is {image.shape[1]}×{image.shape[0]}, the camera "
                             f"{self.camera.width}×{self.camera.height}")
        return cv2.remap(image, self.map_x, self.map_y, interpolation=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REFLECT_101)
