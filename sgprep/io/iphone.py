"""ScanNet++ iPhone streams: ``depth.bin`` in both of its encodings and ``rgb.mkv``, read one frame
at a time and never whole (docs/datasets.md, ScanNet++).

``depth.bin`` holds 256×192 depth frames, index = video frame index, in one of two encodings, told
apart from the first bytes:

1. the whole file is one raw DEFLATE stream (``zlib`` ``wbits=-15``) of float32 **metres**,
   shape (-1, 192, 256): decompressed as a stream, frame by frame;
2. per frame ``[uint32 LE size][payload]``: the payload an LZ4 block of uint16 **millimetres**
   (192·256·2 bytes uncompressed), else raw DEFLATE of float32 metres. The record heads are
   walked once (seeks only), so any frame is read directly.

Both give uint16 millimetres (0 = no measurement), as every other depth in sgprep. A cut file
costs the frames from the cut on, each a DataError naming the file and the frame.

``rgb.mkv`` (1920×1440, 60 fps) is decoded with PyAV, one frame after the other; a request for an
earlier frame than the last decoded reopens the stream. Its size comes from the stream header and
its frame count from demuxing packets, with no frame decoded. A stream ending well before the frame
count its header's duration declares is cut (a DataError per frame from the cut on, as for
``depth.bin``); one ending where the header says simply holds no such frame (missing).
"""

from __future__ import annotations

import struct
import threading
import zlib
from collections import OrderedDict
from pathlib import Path

import numpy as np

from sgprep.errors import DataError, MissingFileError
from sgprep.io.files import os_problem

DEPTH_WIDTH, DEPTH_HEIGHT = 256, 192
_PIXELS = DEPTH_WIDTH * DEPTH_HEIGHT
_RECORD = struct.Struct("<I")
_MAX_RECORD = 4 * _PIXELS + (1 << 16)  # a deflated float32 frame never grows past this
_REDOWNLOAD = "re-download the scene's iphone/ folder"
KEEP = 8  # recently decoded frames kept, so that a few threads asking slightly out of order never restart


def absent(path: Path, problem: str, fix: str = _REDOWNLOAD) -> MissingFileError:
    """A :class:`MissingFileError` saying ``problem``: a frame the stream does not hold is missing
    (the frame is skipped as missing), not unreadable."""
    err = MissingFileError(path, fix)
    err.problem = problem
    return err


def _lz4_block(payload: bytes) -> np.ndarray | None:
    import lz4.block  # the `scannetpp` extra

    try:
        raw = lz4.block.decompress(payload, uncompressed_size=2 * _PIXELS)
    except (lz4.block.LZ4BlockError, ValueError):
        return None
    return np.frombuffer(raw, "<u2").reshape(DEPTH_HEIGHT, DEPTH_WIDTH) if len(raw) == 2 * _PIXELS else None


def _deflated_metres(payload: bytes) -> np.ndarray | None:
    try:
        raw = zlib.decompress(payload, wbits=-15)
    except zlib.error:
        return None
    return _to_mm(raw) if len(raw) == 4 * _PIXELS else None


def _to_mm(raw: bytes) -> np.ndarray:
    metres = np.frombuffer(raw, "<f4").reshape(DEPTH_HEIGHT, DEPTH_WIDTH)
    with np.errstate(invalid="ignore"):
        mm = np.where(np.isfinite(metres) & (metres > 0), np.round(metres * 1000.0), 0)
    return np.clip(mm, 0, 65535).astype(np.uint16)


def decode_record(payload: bytes) -> np.ndarray | None:
    """One per-frame payload of encoding 2 → (192, 256) uint16 mm, or None when it is neither an LZ4
    block of uint16 mm nor raw DEFLATE of float32 metres."""
    image = _lz4_block(payload)
    return image if image is not None else _deflated_metres(payload)


class DepthBin:
    """One ``depth.bin``; thread-safe. :meth:`frame` returns (192, 256) uint16 mm of frame ``i``."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._lock = threading.Lock()
        self.cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._stream = None  # encoding 1: (decompressor, next frame index, unconsumed bytes, file)
        try:
            with open(self.path, "rb") as fh:
                self.size = fh.seek(0, 2)
                fh.seek(0)
                head = fh.read(_RECORD.size + _MAX_RECORD)
        except FileNotFoundError:
            raise MissingFileError(self.path, _REDOWNLOAD) from None
        except OSError as err:
            raise os_problem(self.path, err) from None
        if not self.size:
            raise DataError(self.path, "is empty", _REDOWNLOAD)
        self.records = self._walk() if self._per_frame(head) else None

    @property
    def encoding(self) -> int:
        """1: one DEFLATE stream of float32 metres; 2: size-prefixed per-frame records."""
        return 1 if self.records is None else 2

    def _per_frame(self, head: bytes) -> bool:
        if len(head) < _RECORD.size:
            return False
        (n,) = _RECORD.unpack_from(head)
        return 0 < n <= _MAX_RECORD and len(head) >= _RECORD.size + n and \
            decode_record(head[_RECORD.size:_RECORD.size + n]) is not None

    def _walk(self) -> list[tuple[int, int]]:
        """(offset, size) of every complete record; ``self.cut`` is the frame a truncated file breaks at."""
        records, offset = [], 0
        self.cut = None
        with open(self.path, "rb") as fh:
            while offset < self.size:
                fh.seek(offset)
                head = fh.read(_RECORD.size)
                (n,) = _RECORD.unpack(head) if len(head) == _RECORD.size else (0,)
                if not 0 < n <= _MAX_RECORD or offset + _RECORD.size + n > self.size:
                    self.cut = len(records)
                    break
                records.append((offset + _RECORD.size, n))
                offset += _RECORD.size + n
        return records

    def frame(self, index: int) -> np.ndarray:
        """(192, 256) uint16 depth of frame ``index`` in millimetres (0 = none); DataError when the file
        ends before it or its record does not decode."""
        with self._lock:
            if index in self.cache:
                return self.cache[index]
            image = self._record(index) if self.records is not None else self._streamed(index)
            return image

    def _keep(self, index: int, image: np.ndarray) -> None:
        self.cache[index] = image
        while len(self.cache) > KEEP:
            self.cache.popitem(last=False)

    def _record(self, index: int) -> np.ndarray:
        if index >= len(self.records):
            said = f"is cut at frame {self.cut} (truncated)" if self.cut is not None else \
                f"holds {len(self.records)} frames, none numbered {index}"
            raise (DataError(self.path, said, _REDOWNLOAD) if self.cut is not None else absent(self.path, said))
        offset, n = self.records[index]
        with open(self.path, "rb") as fh:
            fh.seek(offset)
            image = decode_record(fh.read(n))
        if image is None:
            raise DataError(self.path, f"frame {index} is neither LZ4 uint16 nor DEFLATE float32 depth", _REDOWNLOAD)
        self._keep(index, image)
        return image

    def _streamed(self, index: int) -> np.ndarray:
        if self._stream is None or self._stream[1] > index:
            self._close()
            self._stream = [zlib.decompressobj(wbits=-15), 0, b"", open(self.path, "rb")]
        state = self._stream
        need = 4 * _PIXELS
        while state[1] <= index:
            d, fh = state[0], state[3]
            while len(state[2]) < need and not d.eof:
                data = d.unconsumed_tail or fh.read(1 << 16)
                if not data:
                    break
                try:
                    state[2] += d.decompress(data, need - len(state[2]))
                except zlib.error as err:
                    raise DataError(self.path, f"is not a DEFLATE stream of depth frames ({err})", _REDOWNLOAD) \
                        from None
            if len(state[2]) < need:
                return self._short(index, state)
            raw, state[2] = state[2][:need], state[2][need:]
            self._keep(state[1], _to_mm(raw))
            state[1] += 1
        return self.cache[index]

    def _short(self, index: int, state) -> np.ndarray:
        ended = state[0].eof and not state[2]
        problem = f"holds {state[1]} frames, none numbered {index}" if ended else \
            f"is cut at frame {state[1]} (truncated)"
        raise absent(self.path, problem) if ended else DataError(self.path, problem, _REDOWNLOAD)

    def _close(self) -> None:
        if self._stream is not None:
            self._stream[3].close()
            self._stream = None

    def count(self) -> int:
        """Frames the file holds (encoding 1: decompresses the stream once, keeping nothing)."""
        if self.records is not None:
            return len(self.records)
        d, total = zlib.decompressobj(wbits=-15), 0
        with open(self.path, "rb") as fh:
            while chunk := fh.read(1 << 20):
                try:
                    total += len(d.decompress(chunk))
                except zlib.error:
                    break
        return total // (4 * _PIXELS)


def write_depth_bin(path: str | Path, frames: list[np.ndarray], encoding: int) -> None:
    """Write (192, 256) uint16 mm frames as ``depth.bin``: ``encoding`` 1 (one DEFLATE stream of
    float32 metres) or 2 (size-prefixed LZ4 blocks of uint16 mm), as the ScanNet++ release does."""
    if encoding == 1:
        z = zlib.compressobj(6, zlib.DEFLATED, -15)
        data = b"".join(z.compress((f.astype("<f4") / np.float32(1000)).tobytes()) for f in frames) + z.flush()
    else:
        import lz4.block

        blocks = [lz4.block.compress(np.ascontiguousarray(f, "<u2").tobytes(), store_size=False) for f in frames]
        data = b"".join(_RECORD.pack(len(b)) + b for b in blocks)
    Path(path).write_bytes(data)


class Video:
    """One ``rgb.mkv``, decoded with PyAV one frame at a time; thread-safe."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._lock = threading.Lock()
        self.cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._decoder = None  # (container, frame iterator, next index)
        self._count = None
        self._size = None

    def _open(self):
        import av  # the `scannetpp` extra

        if not self.path.is_file():
            raise MissingFileError(self.path, "download the scene's iphone/rgb.mkv, or extract its frames into rgb/")
        try:
            return av.open(str(self.path))
        except (av.error.FFmpegError, OSError, ValueError) as err:
            raise DataError(self.path, f"is not a readable video ({err})", _REDOWNLOAD) from None

    def size(self) -> tuple[int, int]:
        """(H, W) of the frames, from the stream header."""
        if self._size is None:
            with self._open() as container:
                if not container.streams.video:
                    raise DataError(self.path, "holds no video stream", _REDOWNLOAD)
                ctx = container.streams.video[0].codec_context
                self._size = (ctx.height, ctx.width)
        return self._size

    def count(self) -> int:
        """Frames in the stream, counted by demuxing packets (nothing decoded)."""
        if self._count is None:
            import av

            with self._open() as container:
                try:
                    self._count = sum(1 for p in container.demux(container.streams.video[0]) if p.size)
                except av.error.FFmpegError as err:
                    raise DataError(self.path, f"cannot be demuxed ({err})", _REDOWNLOAD) from None
        return self._count

    def frame(self, index: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of frame ``index`` (0-based, as ffmpeg's ``-start_number 0`` names them)."""
        import av

        with self._lock:
            if index in self.cache:
                return self.cache[index]
            if self._decoder is None or self._decoder[2] > index:
                self.close()
                container = self._open()
                self._decoder = [container, container.decode(video=0), 0]
            state = self._decoder
            try:
                while state[2] <= index:
                    image = next(state[1]).to_ndarray(format="rgb24")
                    self.cache[state[2]] = image
                    while len(self.cache) > KEEP:
                        self.cache.popitem(last=False)
                    state[2] += 1
            except StopIteration:
                declared = _declared(state[0])
                self.close()
                if state[2] < declared - 1:  # a frame of slack: the header's duration is rounded
                    raise DataError(self.path, f"is cut at frame {state[2]} (truncated: its header declares "
                                    f"{declared} frames)", _REDOWNLOAD) from None
                raise absent(self.path, f"ends before frame {index}") from None
            except av.error.FFmpegError as err:
                self.close()
                raise DataError(self.path, f"frame {index} does not decode ({err})", _REDOWNLOAD) from None
            return self.cache[index]

    def close(self) -> None:
        if self._decoder is not None:
            self._decoder[0].close()
            self._decoder = None


def _declared(container) -> int:
    """Frames a container's header declares (its duration × the stream's average rate; 0 if unsaid):
    what a stream that ends sooner was cut from, as a cut ``depth.bin`` is told from a short one."""
    rate = container.streams.video[0].average_rate if container.streams.video else None
    return int(container.duration * rate / 1_000_000) if container.duration and rate else 0


def write_video(path: str | Path, frames, width: int, height: int, fps: int = 60) -> None:
    """Encode (H, W, 3) uint8 RGB frames into a Matroska H.264 file, bit-exact (no random segment id,
    no library version in the container), so one install writes the same bytes each time."""
    import av

    with av.open(str(path), "w", format="matroska", options={"fflags": "+bitexact"}) as container:
        stream = container.add_stream("libx264", rate=fps, options={"crf": "18", "preset": "veryfast", "threads": "1",
                                                                  "flags": "+bitexact"})
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        for rgb in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(rgb, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
