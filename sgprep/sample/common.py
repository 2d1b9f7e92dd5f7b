"""Helpers both sample writers use: deterministic ids, frames of reference, OBBs, JSON."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from sgprep.io.files import write_text_atomic
from sgprep.sample.room import Room, RoomMesh


#: ``params`` of the segs files, as the real over-segmentation tool writes them.
SEGS_PARAMS = {"kThresh": "0.0001", "segMinVerts": "20", "minPoints": "750", "maxPoints": "30000",
               "thinThresh": "0.05", "flatThresh": "0.001", "minLength": "0.02", "maxLength": "1"}


def held_out_rooms(rooms: int, validation: int | None) -> set[int]:
    """Indices of the rooms a writer marks as validation: the last ``validation`` rooms, or by default
    every third room from the second on (the bundled sample's layout)."""
    if validation is None:
        return {r for r in range(rooms) if r % 3 == 1}
    if not 0 <= validation <= rooms:
        raise ValueError(f"validation rooms must be between 0 and {rooms}, not {validation}")
    return set(range(rooms - validation, rooms))


def random_frame(rng: np.random.Generator, shift: float = 2.0) -> np.ndarray:
    """(4, 4) gravity-preserving rigid transform: any yaw, a translation of up to ``shift`` metres."""
    yaw = rng.uniform(0, 2 * math.pi)
    m = np.eye(4)
    m[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    m[:3, 3] = [*rng.uniform(-shift, shift, 2), rng.uniform(-0.05, 0.05)]
    return m


def obb(points: np.ndarray, yaw_axes: np.ndarray) -> dict:
    """3RScan/SSTK ``obb`` of (N, 3) points along the three (3, 3) row axes."""
    proj = points @ yaw_axes.T
    lo, hi = proj.min(0), proj.max(0)
    centre = ((lo + hi) / 2) @ yaw_axes
    return {"axesLengths": rounded(hi - lo), "centroid": rounded(centre), "max": rounded(points.max(0)),
            "min": rounded(points.min(0)), "normalizedAxes": rounded(yaw_axes.reshape(-1))}


def object_axes(room: Room, oid: int, frame_rotation: np.ndarray) -> np.ndarray:
    """(3, 3) rows = the object's own x, y, z axes expressed in the scan frame."""
    obj = room.by_id()[oid]
    return (frame_rotation @ obj.matrix[:3, :3]).T


def instance_color(instance: int) -> tuple[int, int, int]:
    """A colour unique to each non-zero instance id (odd multiplier: a bijection on 24-bit ints)."""
    c = (instance * 2654435761) & 0xFFFFFF
    return (c >> 16) & 255, (c >> 8) & 255, c & 255


def rounded(values, digits: int = 6) -> list:
    return [round(float(v), digits) for v in np.asarray(values).reshape(-1)]


def write_json(path: Path, data) -> None:
    write_text_atomic(path, json.dumps(data, indent=1) + "\n")


def scan_points(mesh: RoomMesh, to_scan: np.ndarray) -> np.ndarray:
    """Mesh vertices moved from the room frame into the scan's own frame: (V, 3)."""
    return mesh.vertices @ to_scan[:3, :3].T + to_scan[:3, 3]
