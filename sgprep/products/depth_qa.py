"""Pose QA: a frame's rendered depth against its sensor depth. A wrong pose shows as disagreement."""

from __future__ import annotations

import numpy as np
from numba import njit

from sgprep.datasets.frames import Frame
from sgprep.errors import DataError
from sgprep.geometry.camera import Camera


def depth_pixels(color_cam: Camera, depth_cam: Camera) -> np.ndarray:
    """(Hd, Wd) int64: the flat index of the colour pixel centre nearest each depth pixel's (−1 outside
    the colour image). The cameras share the pose, so the map is fixed per scan and exact on surfaces,
    approximate only on depth edges (≤ 0.5 colour px away)."""
    v, u = np.mgrid[0:depth_cam.height, 0:depth_cam.width]
    uc = np.rint(color_cam.fx * (u - depth_cam.cx) / depth_cam.fx + color_cam.cx).astype(np.int64)
    vc = np.rint(color_cam.fy * (v - depth_cam.cy) / depth_cam.fy + color_cam.cy).astype(np.int64)
    inside = (uc >= 0) & (uc < color_cam.width) & (vc >= 0) & (vc < color_cam.height)
    return np.where(inside, vc * color_cam.width + uc, -1)


@njit(cache=True, nogil=True)
def _inverse_at(iz, pixels):
    flat, out = iz.ravel(), np.zeros(pixels.shape, np.float32)
    for i in range(pixels.size):
        j = pixels.flat[i]
        if j >= 0 and flat[j] > 0:
            out.flat[i] = 1.0 / flat[j]
    return out


def depth_at(pixels: np.ndarray, iz: np.ndarray | None = None, depth: np.ndarray | None = None) -> np.ndarray:
    """(Hd, Wd) float32 rendered depth in metres at the depth pixels (0 = no surface or outside), from the
    z-buffer's (H, W) float64 inverse depth ``iz`` or a raycaster's (H, W) float32 ``depth``.

    Args:
        pixels: (Hd, Wd) from :func:`depth_pixels`.
    """
    if iz is not None:
        return _inverse_at(iz, pixels)
    return np.where(pixels >= 0, depth.ravel()[pixels.clip(0)], 0).astype(np.float32)


@njit(cache=True, nogil=True)
def _errors(sensor, rendered, tolerance):
    """|rendered − sensor| (float32) where both are > 0, and how many are below ``tolerance`` (float32,
    as NumPy compares a float32 array with a Python float)."""
    err, m, close = np.empty(sensor.size, np.float32), 0, 0
    for i in range(sensor.size):
        s, r = sensor.flat[i], rendered.flat[i]
        if s > 0 and r > 0:
            err[m] = abs(r - s)
            close += err[m] < tolerance
            m += 1
    return err[:m], close


def _median(x: np.ndarray) -> float:
    """``np.median(x)`` of a 1-D array without NaNs, from one partition at the middle (the largest value
    left of it is the other middle one)."""
    k = len(x) // 2
    part = np.partition(x, k)
    middle = [part[:k].max(), part[k]] if len(x) % 2 == 0 else [part[k]]
    return float(np.median(np.array(middle, x.dtype)))


def depth_qa(frame: Frame, rendered: np.ndarray, depth_cam: Camera, tolerance: float) -> tuple | None:
    """(valid fraction, agreement within ``tolerance`` metres, median |error| in metres) of rendered
    vs sensor depth; None when the depth image cannot be read or is not ``depth_cam``'s size.

    Args:
        rendered: (Hd, Wd) float32 rendered camera-z depth in metres at the depth pixels (:func:`depth_at`).
    """
    try:
        sensor = frame.depth_m()
    except DataError:
        return None
    if sensor.shape != (depth_cam.height, depth_cam.width):
        return None
    err, close = _errors(sensor, rendered, np.float32(tolerance))
    if not len(err):
        return 0.0, None, None
    return len(err) / sensor.size, close / len(err), _median(err)
