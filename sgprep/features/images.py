"""What the backbone is fed: a frame resized and turned as the original does, its object crops, and
the token grid turned back into the ``patches`` table's order (docs/features.md).

Frames: PIL bicubic resize to ``resize`` (width, height) in the stored orientation, then, for a
sideways dataset with ``upright``, a 90° clockwise turn (PIL ``ROTATE_270``: 3RScan's 224×126
becomes 126 wide × 224 high, a 16 × 9 token grid), then ``(x/255 − mean)/std``.
Crops: the ``object_views`` box (pixel edges, exclusive, at ``project``'s resolution) scaled to the
colour image, cut, turned like the frame, resized to ``crop_size``² bicubic, normalised.
"""

from __future__ import annotations

import numpy as np
from PIL import Image

from sgprep.geometry.camera import rotate_image_cw

PATCH = 14


def normalise(rgb: np.ndarray, mean, std) -> np.ndarray:
    """(H, W, 3) uint8 → (3, H, W) float32 ``(x/255 − mean)/std`` (torchvision's ToTensor + Normalize)."""
    x = rgb.astype(np.float32) / np.float32(255.0)
    x = (x - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def resize_bicubic(rgb: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W, 3) uint8 → (height, width, 3) uint8, PIL bicubic (the original's ``Image.resize``)."""
    return np.asarray(Image.fromarray(rgb).resize((width, height), Image.BICUBIC))


def frame_pixels(rgb: np.ndarray, resize: tuple[int, int], turn: bool) -> np.ndarray:
    """(H, W, 3) uint8 frame → (h, w, 3) uint8 model pixels: resized to ``resize`` (width, height),
    turned 90° clockwise when ``turn``. Both sides must be multiples of 14."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"a frame must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if resize[0] % PATCH or resize[1] % PATCH:
        raise ValueError(f"resize {resize} is not a multiple of {PATCH} px")
    small = resize_bicubic(rgb, *resize)
    return rotate_image_cw(small) if turn else small


def frame_input(rgb: np.ndarray, resize: tuple[int, int], turn: bool, mean, std) -> np.ndarray:
    """(H, W, 3) uint8 frame → (3, h, w) float32 model input: :func:`frame_pixels`, normalised."""
    return normalise(frame_pixels(rgb, resize, turn), mean, std)


def token_grid(resize: tuple[int, int]) -> tuple[int, int]:
    """(rows, cols) of patch tokens of a frame resized to ``resize`` (width, height), stored orientation."""
    return resize[1] // PATCH, resize[0] // PATCH


def to_patch_order(tokens: np.ndarray, rows: int, cols: int, turned: bool) -> np.ndarray:
    """(rows·cols, D) patch tokens of the model's input, row-major → (rows·cols, D) in the stored
    orientation's row-major order (``patches.labels``' order). A turned input has a (cols, rows)
    grid; turning it back counter-clockwise undoes :func:`rotate_image_cw`."""
    if not turned:
        return tokens
    grid = tokens.reshape(cols, rows, -1)
    return np.ascontiguousarray(np.rot90(grid, 1)).reshape(rows * cols, -1)


def scale_box(box, sx: float, sy: float, width: int, height: int) -> tuple[int, int, int, int]:
    """A box ``x0, y0, x1, y1`` (pixel edges, exclusive) at one resolution → at another ``sx, sy``
    times as large, edges outwards (floor / ceil), clamped to ``width × height``, at least 1 px."""
    x0, y0 = int(np.floor(box[0] * sx)), int(np.floor(box[1] * sy))
    x1, y1 = int(np.ceil(box[2] * sx)), int(np.ceil(box[3] * sy))
    x0, y0 = min(max(x0, 0), width - 1), min(max(y0, 0), height - 1)
    return x0, y0, min(max(x1, x0 + 1), width), min(max(y1, y0 + 1), height)


def crop(rgb: np.ndarray, box, turn: bool) -> np.ndarray:
    """The (y1−y0, x1−x0, 3) pixels of ``box`` (stored orientation), turned clockwise when ``turn``:
    the same pixels as the upright image cut by ``crops_upright``."""
    x0, y0, x1, y1 = box
    part = rgb[y0:y1, x0:x1]
    return rotate_image_cw(part) if turn else np.ascontiguousarray(part)


def crop_pixels(rgb: np.ndarray, boxes, scale: tuple[float, float], turn: bool, size: int) -> np.ndarray:
    """(L, size, size, 3) uint8 pixels of one view's L crop ``boxes`` (at ``project``'s resolution,
    ``scale`` = colour size / that size): cut, turned, resized."""
    h, w = rgb.shape[:2]
    return np.stack([resize_bicubic(crop(rgb, scale_box(b, *scale, w, h), turn), size, size) for b in boxes])


def crop_inputs(rgb: np.ndarray, boxes, scale: tuple[float, float], turn: bool, size: int, mean, std) -> np.ndarray:
    """(L, 3, size, size) float32 inputs of one view's L crop ``boxes``: :func:`crop_pixels`, normalised."""
    return np.stack([normalise(p, mean, std) for p in crop_pixels(rgb, boxes, scale, turn, size)])
