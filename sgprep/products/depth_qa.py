"""Pose QA: a frame's rendered depth against its sensor depth. A wrong pose shows as disagreement."""

from __future__ import annotations

import numpy as np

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


def depth_qa(frame: Frame, rendered: np.ndarray, depth_cam: Camera, tolerance: float) -> tuple | None:
    """(valid fraction, agreement within ``tolerance`` metres, median |error| in metres) of rendered
    vs sensor depth; None when the depth image cannot be read or is not ``depth_cam``'s size.

    Args:
        rendered: (Hd, Wd) float32 rendered camera-z depth in metres at the depth pixels
            (:func:`depth_pixels`; 0 = no surface or outside the colour image).
    """
    try:
        sensor = frame.depth_m()
    except DataError:
        return None
    if sensor.shape != (depth_cam.height, depth_cam.width):
        return None
    valid = (sensor > 0) & (rendered > 0)
    if not valid.any():
        return 0.0, None, None
    err = np.abs(rendered[valid] - sensor[valid])
    return float(valid.mean()), float((err < tolerance).mean()), float(np.median(err))
