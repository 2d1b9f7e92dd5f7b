"""Stable, distinct colours: an object's colour is a function of (room, instance id) alone, never of the
order things are drawn in, so it is the same in every picture of every scan of its room; and the
objects of one room get different entries of a perceptually spaced palette, so they stay apart.

:data:`PALETTE` holds 64 colours chosen greedily (Glasbey's method) from the sRGB grid of step 8
with CIELAB lightness 30–90, each the farthest by CIEDE2000 from black, white and every colour before
it. Any two of them differ by ΔE2000 ≥ 13 (tests/test_viz.py measures it). A room turns the palette
by an offset of its own, so instance ids ``i`` and ``j`` of one room share a colour only when
``i ≡ j (mod 64)``: never in a room whose ids span fewer than 64 values.
"""

from __future__ import annotations

import hashlib

import numpy as np

#: Change classes of :mod:`sgprep.products.temporal`, in RGB.
CHANGE_COLORS = {"unchanged": (150, 150, 150), "rigid": (230, 120, 20), "nonrigid": (170, 60, 200),
                 "removed": (220, 30, 30), "new": (30, 170, 60), "absent": (90, 90, 90)}

PALETTE = tuple(tuple(int(h[k:k + 2], 16) for k in (0, 2, 4)) for h in (
    "c000ff", "e03800", "388800", "0088c8", "d8a000", "80ff00", "ff88a8", "900040", "00c0b0", "604800",
    "005850", "787080", "b8b0ff", "2040a0", "a0a090", "ffb898", "80d8ff", "e8e098", "a07860", "f00058",
    "803018", "781888", "305010", "686858", "f878ff", "7070d8", "40ffb8", "588888", "98a800", "f8d0e8",
    "b05890", "ff8000", "907818", "00c048", "b8d8c8", "584050", "a8a0b0", "ff7060", "006080", "008860",
    "a05800", "5800f8", "20f8ff", "905858", "78a880", "b08088", "404850", "70a8ff", "ffd800", "685040",
    "685890", "00a8c8", "a080b8", "d8c8b8", "a8b8c0", "ff00c0", "a0d890", "808858", "c01028", "b89868",
    "d8e0ff", "c8e000", "ffc880", "606800"))


def object_color(room: str, instance: int) -> tuple[int, int, int]:
    """(r, g, b) uint8 of ``instance`` in ``room``; instance 0 (unannotated) is black."""
    if instance == 0:
        return (0, 0, 0)
    offset = int.from_bytes(hashlib.sha256(room.encode()).digest()[:4], "little")
    return PALETTE[(instance - 1 + offset) % len(PALETTE)]


def palette(room: str, ids) -> np.ndarray:
    """(max id + 1, 3) uint8 RGB lookup of ``ids`` (others and 0 black): ``palette[id_map]`` colours a map."""
    ids = [int(i) for i in ids]
    lut = np.zeros((max(ids, default=0) + 1, 3), np.uint8)
    for i in ids:
        lut[i] = object_color(room, i)
    return lut


def ink(rgb) -> tuple[int, int, int]:
    """Black or white, whichever reads better on ``rgb`` (by its relative luminance)."""
    r, g, b = (c / 255 for c in rgb)
    return (0, 0, 0) if 0.2126 * r + 0.7152 * g + 0.0722 * b > 0.45 else (255, 255, 255)
