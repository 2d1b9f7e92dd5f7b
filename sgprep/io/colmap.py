"""COLMAP text models (``cameras.txt``, ``images.txt``), as ScanNet++ ships them for its iPhone and DSLR.

``images.txt`` stores **world-to-camera** poses: ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME``
(Hamilton quaternion, w first; ``x_c = R x_w + t``), each image line followed by its POINTS2D line,
which may be empty; ``#`` lines are comments. COLMAP puts the centre of the top-left pixel at
(0.5, 0.5): :func:`read_cameras` returns ``K`` with that half pixel taken off ``cx, cy``, so that
pixel centres sit at integers as everywhere in sgprep (docs/conventions.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sgprep.errors import DataError
from sgprep.io.files import read_regular

#: model → number of parameters (``fx fy cx cy`` first, or ``f cx cy``)
MODELS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8, "OPENCV_FISHEYE": 8}
_FIX = "re-download the scene's colmap/ folder"


@dataclass(frozen=True)
class ColmapCamera:
    """One camera: ``model``, image ``width × height``, (3, 3) ``K`` (pixel centres at integers) and the
    distortion parameters after the intrinsics (OPENCV: k1 k2 p1 p2; OPENCV_FISHEYE: k1..k4)."""

    model: str
    width: int
    height: int
    K: np.ndarray
    distortion: tuple[float, ...]


def _lines(path: Path) -> list[str]:
    text = read_regular(path, _FIX).decode("utf-8", "replace")
    return [line for line in text.splitlines() if not line.startswith("#")]


def read_cameras(path: str | Path) -> dict[int, ColmapCamera]:
    """``cameras.txt`` → camera id → :class:`ColmapCamera`; DataError for a malformed line."""
    path, out = Path(path), {}
    for n, line in enumerate(_lines(path), 1):
        if not line.strip():
            continue
        parts = line.split()
        try:
            cam_id, model, width, height = int(parts[0]), parts[1], int(parts[2]), int(parts[3])
            params = [float(v) for v in parts[4:]]
        except (IndexError, ValueError):
            raise DataError(path, f"camera line {n} is not 'ID MODEL WIDTH HEIGHT PARAMS…' ({line[:60]!r})", _FIX) \
                from None
        if model not in MODELS or len(params) != MODELS[model]:
            raise DataError(path, f"camera {cam_id} has model {model} with {len(params)} parameters",
                            f"sgprep reads {', '.join(MODELS)}")
        fx, fy, rest = (params[0], params[0], params[1:]) if model.startswith("SIMPLE") or model == "RADIAL" \
            else (params[0], params[1], params[2:])
        k = np.array([[fx, 0, rest[0] - 0.5], [0, fy, rest[1] - 0.5], [0, 0, 1.0]])
        out[cam_id] = ColmapCamera(model, width, height, k, tuple(rest[2:]))
    return out


def quaternion_matrix(q) -> np.ndarray:
    """(4,) Hamilton quaternion ``w x y z`` → (3, 3) rotation (normalised first)."""
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def matrix_quaternion(r: np.ndarray) -> np.ndarray:
    """(3, 3) rotation → (4,) quaternion ``w x y z`` with w ≥ 0 (the inverse of :func:`quaternion_matrix`)."""
    w = np.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = np.copysign(np.sqrt(max(0.0, 1 + r[0, 0] - r[1, 1] - r[2, 2])) / 2, r[2, 1] - r[1, 2])
    y = np.copysign(np.sqrt(max(0.0, 1 - r[0, 0] + r[1, 1] - r[2, 2])) / 2, r[0, 2] - r[2, 0])
    z = np.copysign(np.sqrt(max(0.0, 1 - r[0, 0] - r[1, 1] + r[2, 2])) / 2, r[1, 0] - r[0, 1])
    return np.array([w, x, y, z])


def read_images(path: str | Path) -> dict[str, tuple[np.ndarray, int]]:
    """``images.txt`` → image name → ((4, 4) **camera-to-world** pose, camera id). A ``video/`` prefix
    (unreleased data) is dropped from the name; a non-finite or zero quaternion is kept as a NaN
    pose, for the frame to be skipped as invalid."""
    path, out = Path(path), {}
    lines, n = _lines(path), 0
    while n < len(lines):
        line = lines[n]
        if not line.strip():
            n += 1
            continue
        parts = line.split()
        try:
            q, t, cam = [float(v) for v in parts[1:5]], [float(v) for v in parts[5:8]], int(parts[8])
            name = parts[9]
        except (IndexError, ValueError):
            raise DataError(path, f"image line {line[:60]!r} is not 'ID QW QX QY QZ TX TY TZ CAMERA_ID NAME'", _FIX) \
                from None
        w2c = np.eye(4)
        if np.isfinite(q).all() and np.linalg.norm(q) > 0:
            w2c[:3, :3] = quaternion_matrix(q)
            w2c[:3, 3] = t
            pose = np.linalg.inv(w2c)
        else:
            pose = np.full((4, 4), np.nan)
        out[name.removeprefix("video/")] = (pose, cam)
        n += 2  # the POINTS2D line
    return out
