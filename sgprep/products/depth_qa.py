"""Pose QA: a frame's rendered depth against its sensor depth. A wrong pose shows as disagreement."""

from __future__ import annotations

import numpy as np

from sgprep.datasets.frames import Frame
from sgprep.errors import DataError
from sgprep.geometry.camera import Camera


def depth_qa(frame: Frame, rendered: np.ndarray, color_cam: Camera, depth_cam: Camera,
             tolerance: float) -> tuple | None:
    """(valid fraction, agreement within ``tolerance`` metres, median |error| in metres) of rendered
    vs sensor depth; None when the depth image cannot be read or is not ``depth_cam``'s size.

    Args:
        rendered: (H, W) float32 camera-z depth in metres on ``color_cam`` (0 = no surface).

    The rendered depth at each depth pixel is the full-resolution render's at the nearest colour
    pixel centre (≤ 0.5 colour px away: exact on surfaces, approximate only on depth edges).
    """
    try:
        sensor = frame.depth_m()
    except DataError:
        return None
    if sensor.shape != (depth_cam.height, depth_cam.width):
        return None
    v, u = np.mgrid[0:depth_cam.height, 0:depth_cam.width]
    uc = np.rint(color_cam.fx * (u - depth_cam.cx) / depth_cam.fx + color_cam.cx).astype(np.int64)
    vc = np.rint(color_cam.fy * (v - depth_cam.cy) / depth_cam.fy + color_cam.cy).astype(np.int64)
    inside = (uc >= 0) & (uc < color_cam.width) & (vc >= 0) & (vc < color_cam.height)
    at = np.zeros(sensor.shape, np.float32)
    at[inside] = rendered[vc[inside], uc[inside]]
    valid = (sensor > 0) & (at > 0)
    if not valid.any():
        return 0.0, None, None
    err = np.abs(at[valid] - sensor[valid])
    return float(valid.mean()), float((err < tolerance).mean()), float(np.median(err))
