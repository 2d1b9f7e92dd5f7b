"""Integrity of a baseline JPEG's entropy-coded data, without decoding a pixel.

OpenCV (libjpeg) decodes a JPEG whose body is corrupt without an error: it prints "Corrupt JPEG
data" on stderr and returns an image with smeared blocks. :func:`jpeg_body_problem` walks the
Huffman codes of every block instead (in numba, about a third of a decode's time) and says whether
the scan holds exactly the blocks the header declares, as libjpeg's own warnings do: a code that
is in no table, a marker before the last block, or bytes left after it. Progressive and
arithmetic-coded JPEGs are not walked (neither dataset uses them).
"""

from __future__ import annotations

import numpy as np
from numba import njit

_BASELINE = (0xC0, 0xC1)  # SOF0 baseline, SOF1 extended sequential (Huffman)


def _tables(counts: bytes, values: bytes) -> np.ndarray:
    """(3, 18) int64 rows maxcode, valptr, mincode by code length (1..16) of a DHT table."""
    out = np.full((3, 18), -1, np.int64)
    code = k = 0
    for length in range(1, 17):
        n = counts[length - 1]
        if n:
            out[1, length], out[2, length], out[0, length] = k, code, code + n - 1
            k += n
            code += n
        code <<= 1
    out[0, 17] = 1 << 30  # sentinel: no code is longer than 16 bits
    return out


def _parse(data: bytes):
    """The header facts the walk needs, or a str problem, or None when the JPEG is not baseline."""
    pos, tables, values, restart, frame = 2, {}, {}, 0, None
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return "a marker is expected between segments"
        marker = data[pos + 1]
        if marker == 0xFF:
            pos += 1
            continue
        length = int.from_bytes(data[pos + 2:pos + 4], "big")
        seg = data[pos + 4:pos + 2 + length]
        if marker in (0xC2, 0xC3) or 0xC5 <= marker <= 0xCF and marker not in (0xC8, 0xCC):
            return None  # progressive, lossless or arithmetic: not walked
        if marker in _BASELINE:
            n = seg[5]
            frame = (int.from_bytes(seg[1:3], "big"), int.from_bytes(seg[3:5], "big"),
                     {seg[6 + 3 * i]: (seg[7 + 3 * i] >> 4, seg[7 + 3 * i] & 15) for i in range(n)})
        elif marker == 0xC4:
            i = 0
            while i + 17 <= len(seg):
                cls_id, counts = seg[i], seg[i + 1:i + 17]
                total = sum(counts)
                tables[cls_id], values[cls_id] = _tables(counts, b""), np.frombuffer(
                    seg[i + 17:i + 17 + total], np.uint8).astype(np.int64)
                i += 17 + total
        elif marker == 0xDD:
            restart = int.from_bytes(seg[0:2], "big")
        elif marker == 0xDA:
            if frame is None:
                return "the scan starts before the frame header"
            return frame, tables, values, restart, seg, pos + 2 + length
        pos += 2 + length
    return "it has no scan"


def jpeg_body_problem(data: bytes) -> str | None:
    """Why a JPEG's entropy-coded data does not hold exactly the blocks its header declares, or None
    (also None for a JPEG that is not baseline Huffman, which is not walked)."""
    parsed = _parse(data)
    if parsed is None or isinstance(parsed, str):
        return parsed
    (height, width, sampling), tables, values, restart, sos, start = parsed
    hmax = max(h for h, _ in sampling.values())
    vmax = max(v for _, v in sampling.values())
    comps = [(sos[1 + 2 * i], sos[2 + 2 * i]) for i in range(sos[0])]
    try:
        layout = np.array([(sampling[c][0], sampling[c][1], t >> 4, t & 15) for c, t in comps], np.int64)
        codes = np.stack([np.stack([tables[t] for t in layout[:, 2]]), np.stack([tables[16 | t] for t in layout[:, 3]])])
    except KeyError:
        return "its scan names a component or Huffman table its header lacks"
    if len(comps) == 1:  # a non-interleaved scan: one block per MCU over the component's own size
        h, v = sampling[comps[0][0]]
        cols, rows = -(-(-(-width * h // hmax)) // 8), -(-(-(-height * v // vmax)) // 8)
        layout[0, 0] = layout[0, 1] = 1
    else:
        cols, rows = -(-width // (8 * hmax)), -(-height // (8 * vmax))
    vals = np.zeros((2, len(comps), 256), np.int64)
    for i, (_, _, tdc, tac) in enumerate(layout):
        vals[0, i, :len(values[tdc])], vals[1, i, :len(values[16 | tac])] = values[tdc], values[16 | tac]
    status = _walk(np.frombuffer(data, np.uint8), start, layout, codes, vals, cols * rows, restart)
    return None if status == 0 else _STATUS[status]


_STATUS = {1: "a Huffman code is in no table (corrupt data)", 2: "the data ends before its last block (corrupt "
           "data)", 3: "bytes are left after its last block (corrupt data)", 4: "a restart marker is missing or out "
           "of order (corrupt data)"}


_PEEK = 9  # bits looked up at once: nearly every code is this short


@njit(cache=True)
def _lookup(codes, vals):
    """(2, components, 2**_PEEK) int64: for the next _PEEK bits, code length << 8 | symbol, or 0
    when the code is longer (then decoded bit by bit)."""
    out = np.zeros((2, codes.shape[1], 1 << _PEEK), np.int64)
    for kind in range(2):
        for c in range(codes.shape[1]):
            for length in range(1, _PEEK + 1):
                top = codes[kind, c, 0, length]
                if top < 0:
                    continue
                for code in range(codes[kind, c, 2, length], top + 1):
                    sym = vals[kind, c, codes[kind, c, 1, length] + code - codes[kind, c, 2, length]]
                    shift = _PEEK - length
                    out[kind, c, code << shift:(code + 1) << shift] = length << 8 | sym
    return out


@njit(cache=True)
def _walk(buf, pos, layout, codes, vals, mcus, restart):
    """0 when the scan from ``pos`` holds exactly ``mcus`` MCUs, else the :data:`_STATUS` code.
    ``codes``: (2 = DC/AC, components, 3 = maxcode/valptr/mincode, 18) tables; ``vals`` their symbols.
    The bit reader lives in locals (``acc`` holds ``have`` unread bits; ``stop``: a marker is next)."""
    lut = _lookup(codes, vals)
    n = len(buf)
    acc = 0
    have = 0
    stop = False
    for m in range(mcus):
        if restart and m and m % restart == 0:  # drop the padding bits, then RSTn in order
            if have >= 8 or not stop or pos + 1 >= n or buf[pos + 1] != 0xD0 + ((m // restart - 1) & 7):
                return 4
            pos, acc, have, stop = pos + 2, 0, 0, False
        for c in range(layout.shape[0]):
            for _ in range(layout[c, 0] * layout[c, 1]):
                k = 0
                while k < 64:
                    while have <= 48 and not stop:  # refill whole bytes
                        if pos >= n or (buf[pos] == 0xFF and (pos + 1 >= n or buf[pos + 1] != 0)):
                            stop = True
                        else:
                            acc = ((acc << 8) | buf[pos]) & 0xFFFFFFFFFFFFFF
                            pos += 2 if buf[pos] == 0xFF else 1  # 0xFF 0x00 is a stuffed 0xFF
                            have += 8
                    kind = 0 if k == 0 else 1
                    peek = (acc << _PEEK >> have) & ((1 << _PEEK) - 1) if have < _PEEK else (acc >> (have - _PEEK)) & ((1 << _PEEK) - 1)
                    hit = lut[kind, c, peek]
                    if hit and (hit >> 8) <= have:
                        have -= hit >> 8
                        sym = hit & 255
                    else:  # a longer code, bit by bit
                        code = 0
                        sym = -1
                        for length in range(1, 17):
                            if have == 0:
                                return 2
                            have -= 1
                            code = (code << 1) | ((acc >> have) & 1)
                            top = codes[kind, c, 0, length]
                            if top >= 0 and code <= top:
                                sym = vals[kind, c, codes[kind, c, 1, length] + code - codes[kind, c, 2, length]]
                                break
                        if sym < 0:
                            return 1
                    run = 0 if k == 0 else sym >> 4
                    size = sym if k == 0 else sym & 15
                    if size > have:
                        return 2
                    have -= size  # the coefficient's own bits
                    if k > 0 and sym == 0:
                        break  # end of block
                    k += run + 1
    # what remains before the next marker must be the last byte's padding
    return 0 if have < 8 and stop and pos + 1 < n and buf[pos] == 0xFF else 3
