"""Image codecs for the frame files: JPEG through libjpeg-turbo in strict mode (simplejpeg), PNG
through OpenCV (RGB order), 16-bit PGM by hand.

The PGM writer matches ScanNet's SensorData exporter (``P5``, a comment line, big-endian uint16,
maxval 65535), which OpenCV, PIL and imageio all read.
"""

from __future__ import annotations

import re

import cv2
import numpy as np
import simplejpeg

_PGM = re.compile(rb"^P5\s+(?:#[^\n]*\n\s*)*(\d+)\s+(?:#[^\n]*\n\s*)*(\d+)\s+(?:#[^\n]*\n\s*)*(\d+)\s")


def _truncated(data: bytes) -> bool:
    """A JPEG must end with its EOI marker (``FF D9`` never occurs inside entropy-coded data) and a
    PNG with its IEND chunk; OpenCV decodes a truncated file without an error, padding it grey."""
    if data[:2] == b"\xff\xd8":
        return b"\xff\xd9" not in data[-64:]
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return b"IEND" not in data[-16:]
    return False


def decode_color(data: bytes) -> np.ndarray:
    """JPEG/PNG bytes → (H, W, 3) uint8 RGB. Raises ``ValueError`` when empty, truncated or undecodable,
    or when a JPEG's entropy-coded body does not hold the blocks its header declares.

    A JPEG is decoded by libjpeg-turbo with its warnings made errors (simplejpeg's ``strict``): a
    code in no Huffman table, a marker before the last block or bytes after it, which OpenCV (the
    same libjpeg) only prints on stderr while returning smeared pixels. The pixels are OpenCV's
    (the same library and the same default DCT and upsampling)."""
    if not data:
        raise ValueError("is empty")
    if _truncated(data):
        raise ValueError("is truncated")
    if data[:2] == b"\xff\xd8":
        try:
            return simplejpeg.decode_jpeg(data, colorspace="RGB", strict=True)
        except ValueError as err:  # libjpeg's own words, e.g. "Corrupt JPEG data: bad Huffman code"
            raise ValueError(f"not a decodable JPEG ({err})") from None
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("not a decodable colour image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


_SOF = set(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # start-of-frame markers (not DHT, JPG, DAC)


def color_size(data: bytes) -> tuple[int, int]:
    """(height, width) of JPEG/PNG bytes from their header, without decoding the pixels (as cheap
    as a stat, where a decode of 960×540 costs milliseconds). Raises ``ValueError`` as
    :func:`decode_color` does when the bytes are empty, truncated or not a JPEG/PNG."""
    if not data:
        raise ValueError("is empty")
    if _truncated(data):
        raise ValueError("is truncated")
    height, width, _ = _color_header(data)
    return height, width


def _color_header(data: bytes) -> tuple[int, int, int]:
    """(height, width, bytes per pixel) from the header of JPEG/PNG bytes (or their first bytes)."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR" and len(data) >= 26:
        depth, colour = data[24], data[25]
        channels = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}.get(colour, 4)
        return int.from_bytes(data[20:24], "big"), int.from_bytes(data[16:20], "big"), channels * max(1, depth // 8)
    if data[:2] == b"\xff\xd8":
        pos = 2
        while pos + 10 <= len(data) and data[pos] == 0xFF:
            marker = data[pos + 1]
            if marker in _SOF:
                return (int.from_bytes(data[pos + 5:pos + 7], "big"), int.from_bytes(data[pos + 7:pos + 9], "big"),
                        data[pos + 9])
            if marker == 0xFF:  # fill byte
                pos += 1
            elif 0xD0 <= marker <= 0xD8 or marker == 0x01:  # markers without a length
                pos += 2
            else:
                pos += 2 + int.from_bytes(data[pos + 2:pos + 4], "big")
    raise ValueError("not a decodable colour image")


#: How far into a file :func:`encoded_size_bound` needs to look (JPEG metadata segments come first).
HEADER_BYTES = 1 << 17


def encoded_size_bound(head: bytes) -> int:
    """The most bytes a JPEG, PNG or 16-bit PGM file can hold, given its first :data:`HEADER_BYTES`:
    its pixels (width × height × bytes per pixel, what the header says) plus 1/64 and 64 KiB of
    headroom for metadata and PNG's chunk overhead; a file larger than this is corrupt or a
    decompression bomb, and is never read whole. Raises ``ValueError`` when the header is unreadable."""
    if head[:2] == b"P5":
        m = _PGM.match(head)
        if m is None:
            raise ValueError("not a binary (P5) PGM")
        width, height, maxval = (int(g) for g in m.groups())
        return m.end() + width * height * (2 if maxval > 255 else 1)
    height, width, channels = _color_header(head)
    raw = height * width * channels
    return raw + raw // 64 + (1 << 16)


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    """(H, W, 3) uint8 RGB → JPEG bytes (deterministic for a given OpenCV build)."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


def decode_png16(data: bytes) -> np.ndarray:
    """16-bit single-channel PNG bytes → (H, W) uint16."""
    if not data or _truncated(data):
        raise ValueError("is empty or truncated")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.ndim != 2:
        raise ValueError("not a 16-bit single-channel PNG")
    return img


def encode_png(image: np.ndarray) -> bytes:
    """(H, W) uint8/uint16 or (H, W, 3) uint8 RGB → PNG bytes (lossless)."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", image)
    assert ok
    return buf.tobytes()


def decode_pgm16(data: bytes) -> np.ndarray:
    """Binary PGM (P5, maxval > 255, big-endian) bytes → (H, W) uint16."""
    m = _PGM.match(data)
    if m is None:
        raise ValueError("not a binary (P5) PGM")
    width, height, maxval = (int(g) for g in m.groups())
    if maxval < 256:
        raise ValueError(f"PGM maxval {maxval} is 8-bit, depth must be 16-bit")
    body = data[m.end():]
    if len(body) < 2 * width * height:
        raise ValueError(f"PGM is truncated ({len(body)} of {2 * width * height} bytes)")
    return np.frombuffer(body, ">u2", count=width * height).reshape(height, width).astype(np.uint16)


def encode_pgm16(depth: np.ndarray, depth_shift: int = 1000) -> bytes:
    """(H, W) uint16 → P5 16-bit big-endian PGM bytes, with SensorData's comment line."""
    h, w = depth.shape
    head = f"P5\n# data values are 16-bit each; depth shift is {depth_shift}\n{w} {h}\n65535\n"
    return head.encode("ascii") + depth.astype(">u2").tobytes()
