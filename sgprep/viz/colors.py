"""Stable colours: an object's colour is a function of (room, instance id) alone, never of the order
things are drawn in, so it is the same in every picture of every scan of its room."""

from __future__ import annotations

import colorsys
import hashlib

import numpy as np

#: Change classes of :mod:`sgprep.products.temporal`, in RGB.
CHANGE_COLORS = {"unchanged": (150, 150, 150), "rigid": (230, 120, 20), "nonrigid": (170, 60, 200),
                 "removed": (220, 30, 30), "new": (30, 170, 60), "absent": (90, 90, 90)}


def object_color(room: str, instance: int) -> tuple[int, int, int]:
    """(r, g, b) uint8 of ``instance`` in ``room``; instance 0 (unannotated) is black."""
    if instance == 0:
        return (0, 0, 0)
    digest = hashlib.sha256(f"{room}/{instance}".encode()).digest()
    hue = int.from_bytes(digest[:4], "little") / 2 ** 32
    sat = 0.55 + 0.4 * digest[4] / 255
    val = 0.75 + 0.25 * digest[5] / 255
    return tuple(int(round(255 * c)) for c in colorsys.hsv_to_rgb(hue, sat, val))


def palette(room: str, ids) -> np.ndarray:
    """(max id + 1, 3) uint8 RGB lookup of ``ids`` (others and 0 black): ``palette[id_map]`` colours a map."""
    ids = [int(i) for i in ids]
    lut = np.zeros((max(ids, default=0) + 1, 3), np.uint8)
    for i in ids:
        lut[i] = object_color(room, i)
    return lut
