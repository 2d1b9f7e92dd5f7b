"""Text on pictures, drawn by one path that measures what it draws: :func:`draw` paints a string once
(thickness 1, anti-aliased) on an optional background box of exactly the size OpenCV reports for that
string, so nothing leaks past the box. (A black shadow drawn thicker than the text, as sgprep did
before, is wider than the text under OpenCV 5 and leaves ghost glyphs.) :func:`titled` adds a title
band, and :class:`Layout` places labels where they collide with nothing already placed.

Boxes are (x0, y0, x1, y1) pixels, x1 and y1 exclusive; an origin is the text's baseline start.
"""

from __future__ import annotations

import cv2
import numpy as np

FONT = cv2.FONT_HERSHEY_SIMPLEX
PAD = 2  # pixels of background around a string


def box(text: str, org, scale: float) -> tuple[int, int, int, int]:
    """The box :func:`draw` paints for ``text`` at baseline origin ``org`` (x, y) and font ``scale``."""
    (w, h), base = cv2.getTextSize(text, FONT, scale, 1)
    x, y = int(org[0]), int(org[1])
    return x - PAD, y - h - PAD, x + w + PAD, y + base + PAD


def draw(img: np.ndarray, text: str, org, scale: float = 0.4, color=(255, 255, 255), background=(0, 0, 0)):
    """Draw ``text`` on (H, W, 3) uint8 ``img`` in place, on a filled ``background`` box (None: none);
    returns the box."""
    x0, y0, x1, y1 = box(text, org, scale)
    if background is not None:
        cv2.rectangle(img, (x0, y0), (x1 - 1, y1 - 1), tuple(int(c) for c in background), -1)
    cv2.putText(img, text, (int(org[0]), int(org[1])), FONT, scale, tuple(int(c) for c in color), 1, cv2.LINE_AA)
    return x0, y0, x1, y1


def centred(img: np.ndarray, text: str, centre, scale: float, color, background=None):
    """Draw ``text`` centred on ``centre`` (x, y); returns its box."""
    (w, h), _ = cv2.getTextSize(text, FONT, scale, 1)
    return draw(img, text, (centre[0] - w / 2, centre[1] + h / 2), scale, color, background)


def titled(img: np.ndarray, title: str, scale: float = 0.45) -> np.ndarray:
    """``img`` below a dark band holding ``title``, wrapped at spaces into as many lines as the width
    needs."""
    lines, words = [], title.split(" ")
    for word in words:
        if lines and cv2.getTextSize(f"{lines[-1]} {word}", FONT, scale, 1)[0][0] <= img.shape[1] - 16:
            lines[-1] = f"{lines[-1]} {word}"
        else:
            lines.append(word)
    band = np.full((8 + 18 * len(lines), img.shape[1], 3), 30, np.uint8)
    for n, line in enumerate(lines):
        draw(band, line, (8, 19 + 18 * n), scale, (255, 255, 255), None)
    return np.concatenate([band, img], 0)


def spans(indices) -> str:
    """Frame indices as sorted ranges: ``0-3, 7, 9-11``."""
    done, runs, start = sorted(indices), [], 0
    for k in range(1, len(done) + 1):
        if k == len(done) or done[k] != done[k - 1] + 1:
            runs.append(str(done[start]) if start == k - 1 else f"{done[start]}-{done[k - 1]}")
            start = k
    return ", ".join(runs)


class Layout:
    """The boxes taken on a picture of ``shape`` (H, W, ...); :meth:`place` finds a free spot."""

    def __init__(self, shape):
        self.height, self.width = shape[:2]
        self.taken: list[tuple[int, int, int, int]] = []

    def free(self, b) -> bool:
        """Whether box ``b`` lies inside the picture and overlaps no taken box."""
        if b[0] < 0 or b[1] < 0 or b[2] > self.width or b[3] > self.height:
            return False
        return not any(b[0] < t[2] and t[0] < b[2] and b[1] < t[3] and t[1] < b[3] for t in self.taken)

    def take(self, b) -> None:
        self.taken.append(tuple(int(v) for v in b))

    def place(self, text: str, origins, scale: float):
        """The first origin of ``origins`` whose box is free (and take it), else None."""
        for org in origins:
            b = box(text, org, scale)
            if self.free(b):
                self.take(b)
                return org
        return None
