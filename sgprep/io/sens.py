"""ScanNet ``.sens`` RGB-D streams (SensorData version 4), read frame by frame.

Layout (little-endian), after ScanNet's ``SensReader``::

    uint32 version=4 | uint64 n | char[n] sensor_name
    float32[16] intrinsic_color, extrinsic_color, intrinsic_depth, extrinsic_depth  (row-major 4×4)
    int32 color_compression (2 = jpeg) | int32 depth_compression (1 = zlib_ushort)
    uint32 color_width, color_height, depth_width, depth_height | float32 depth_shift | uint64 frames
    per frame: float32[16] camera_to_world | uint64 ts_color, ts_depth | uint64 color_bytes, depth_bytes
               | colour payload | depth payload
    uint64 num_imu_frames | IMU records (ignored)

Opening a file scans the frame headers once (seeking over payloads), so a truncated file is
reported immediately with the frame where it breaks; payloads are read on demand.
"""

from __future__ import annotations

import struct
import threading
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Iterable

import numpy as np

from sgprep.errors import DataError
from sgprep.io.files import os_problem, replacing
from sgprep.io.images import color_size, decode_color

COLOR_COMPRESSION = {-1: "unknown", 0: "raw", 1: "png", 2: "jpeg"}
DEPTH_COMPRESSION = {-1: "unknown", 0: "raw_ushort", 1: "zlib_ushort", 2: "occi_ushort"}
_FRAME_HEAD = struct.Struct("<16f4Q")
MAX_SIDE = 65535  # the largest image side a JPEG can state


@dataclass(frozen=True)
class SensHeader:
    """Stream-level fields of a ``.sens`` file. Matrices are (4, 4) float64."""

    sensor_name: str
    intrinsic_color: np.ndarray
    extrinsic_color: np.ndarray
    intrinsic_depth: np.ndarray
    extrinsic_depth: np.ndarray
    color_compression: int
    depth_compression: int
    color_width: int
    color_height: int
    depth_width: int
    depth_height: int
    depth_shift: float
    num_frames: int


class SensFile:
    """A ``.sens`` file opened for random access to its frames (a :class:`~sgprep.frames.FrameSource`)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():  # a FIFO or a device is never opened
            raise DataError(self.path, "is not a regular file" if self.path.exists() else "is missing",
                            "re-download the scene's .sens file")
        self._fh: BinaryIO | None = None
        self._lock = threading.Lock()  # frames may be read from several threads: seek + read as one step
        self.header, self.poses, self._offsets = self._index()

    def _file(self) -> BinaryIO:
        if self._fh is None:
            try:
                self._fh = open(self.path, "rb")
            except OSError as err:
                raise os_problem(self.path, err) from None
        return self._fh

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def __enter__(self) -> SensFile:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        self.close()

    def _read(self, n: int, what: str) -> bytes:
        data = self._file().read(n)
        if len(data) != n:
            raise DataError(self.path, f"is truncated while reading {what}", "re-download the scene's .sens file")
        return data

    def _index(self):
        fh = self._file()
        size = self.path.stat().st_size
        (version,) = struct.unpack("<I", self._read(4, "the version"))
        if version != 4:
            raise DataError(self.path, f"has .sens version {version}, only version 4 is supported")
        (name_len,) = struct.unpack("<Q", self._read(8, "the sensor name"))
        if name_len > 1 << 16:
            raise DataError(self.path, "has an implausible sensor-name length (corrupt header)")
        name = self._read(name_len, "the sensor name").decode("utf-8", "replace")
        mats = np.frombuffer(self._read(4 * 64, "the calibration"), "<f4").astype(np.float64).reshape(4, 4, 4)
        ccomp, dcomp, cw, ch, dw, dh, shift, n = struct.unpack("<iiIIIIfQ", self._read(36, "the header"))
        header = SensHeader(name, *mats, ccomp, dcomp, cw, ch, dw, dh, float(shift), n)
        if ccomp != 2 or dcomp != 1:
            raise DataError(self.path, f"uses colour '{COLOR_COMPRESSION.get(ccomp)}' / depth "
                            f"'{DEPTH_COMPRESSION.get(dcomp)}' compression; sgprep reads jpeg + zlib_ushort")
        self._check_header(header, size - fh.tell())
        poses = np.empty((n, 4, 4))
        offsets = np.empty((n, 4), np.int64)  # colour offset, colour bytes, depth offset, depth bytes
        pos = fh.tell()
        for i in range(n):
            head = self._read(_FRAME_HEAD.size, f"frame {i}'s header")
            vals = _FRAME_HEAD.unpack(head)
            poses[i] = np.array(vals[:16], dtype=np.float64).reshape(4, 4)
            cbytes, dbytes = vals[18], vals[19]
            pos += _FRAME_HEAD.size
            offsets[i] = pos, cbytes, pos + cbytes, dbytes
            pos += cbytes + dbytes
            if pos > size:
                raise DataError(self.path, f"is truncated inside frame {i} of {n}", "re-download the scene's .sens file")
            fh.seek(pos)
        return header, poses, offsets

    def _check_header(self, h: SensHeader, left: int) -> None:
        """Counts and sizes against what the file can hold, before anything is allocated for them: a
        corrupt header must cost this scan, never the memory of the run."""
        fix = "re-download the scene's .sens file"
        if h.num_frames * _FRAME_HEAD.size > left:
            raise DataError(self.path, f"claims {h.num_frames} frames, but its {left} remaining bytes hold at most "
                            f"{left // _FRAME_HEAD.size} frame headers (corrupt header)", fix)
        sizes = (h.color_width, h.color_height, h.depth_width, h.depth_height)
        if not all(0 < v <= MAX_SIDE for v in sizes):
            raise DataError(self.path, f"has image sizes {h.color_width}×{h.color_height} / {h.depth_width}×"
                            f"{h.depth_height}, not within 1…{MAX_SIDE} (corrupt header)", fix)
        if not (np.isfinite(h.depth_shift) and h.depth_shift > 0):
            raise DataError(self.path, f"has depth shift {h.depth_shift}, expected > 0 (depth units per metre, "
                            "1000 for millimetres)", fix)

    def _payload(self, offset: int, n: int, what: str) -> bytes:
        with self._lock:
            self._file().seek(offset)
            return self._read(n, what)

    def where(self, index: int, kind: str) -> str:
        return f"{self.path} (frame {index}, {kind})"

    def color_bytes(self, index: int) -> bytes:
        off, n, _, _ = self._offsets[index]
        return self._payload(int(off), int(n), f"frame {index}'s colour")

    def color(self, index: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of frame ``index``."""
        return self._colour(index, decode_color)

    def color_size(self, index: int) -> tuple[int, int]:
        """(H, W) of frame ``index``'s colour image, from its JPEG header."""
        return self._colour(index, color_size)

    def _colour(self, index: int, decode):
        try:
            return decode(self.color_bytes(index))
        except ValueError as err:
            raise DataError(self.path, f"frame {index}'s colour image is corrupt ({err})") from None

    def depth(self, index: int) -> np.ndarray:
        """(h, w) uint16 depth (units of 1/depth_shift m) of frame ``index``."""
        _, _, off, n = self._offsets[index]
        h = self.header
        data = self._payload(int(off), int(n), f"frame {index}'s depth")
        expected = 2 * h.depth_width * h.depth_height
        try:  # never inflate past the image's size: a corrupt payload may be a decompression bomb
            raw = zlib.decompressobj().decompress(data, expected + 1)
        except zlib.error as err:
            raise DataError(self.path, f"frame {index}'s depth is corrupt ({err})") from None
        if len(raw) != expected:
            raise DataError(self.path, f"frame {index}'s depth has {'more than ' if len(raw) > expected else ''}"
                            f"{len(raw)} bytes, expected {expected}")
        return np.frombuffer(raw, "<u2").reshape(h.depth_height, h.depth_width).copy()


def write_sens(path: str | Path, header: SensHeader, frames: Iterable[tuple[np.ndarray, bytes, np.ndarray]]) -> None:
    """Write a version-4 ``.sens`` file.

    Args:
        header: stream fields; ``num_frames`` must equal the number of frames given.
        frames: ``(pose (4, 4), jpeg bytes, depth (h, w) uint16)`` per frame, in order.
    """
    name = header.sensor_name.encode("utf-8")
    with replacing(Path(path)) as fh:
        fh.write(struct.pack("<IQ", 4, len(name)) + name)
        for m in (header.intrinsic_color, header.extrinsic_color, header.intrinsic_depth, header.extrinsic_depth):
            fh.write(np.asarray(m, "<f4").reshape(16).tobytes())
        fh.write(struct.pack("<iiIIIIfQ", 2, 1, header.color_width, header.color_height, header.depth_width,
                             header.depth_height, header.depth_shift, header.num_frames))
        count = 0
        for i, (pose, jpeg, depth) in enumerate(frames):
            zdepth = zlib.compress(np.ascontiguousarray(depth, "<u2").tobytes(), 6)
            # Timestamps are the frame index (µs), never the clock: reruns are byte-identical.
            fh.write(_FRAME_HEAD.pack(*np.asarray(pose, np.float32).reshape(16), i, i, len(jpeg), len(zdepth)))
            fh.write(jpeg)
            fh.write(zdepth)
            count += 1
        fh.write(struct.pack("<Q", 0))  # no IMU frames
    if count != header.num_frames:
        raise ValueError(f"header says {header.num_frames} frames, {count} were written")
