"""Depth PNGs decoded fast.

A recording's depth PNG (16-bit grey) is most of a frame's read, and most of libpng's time
(through OpenCV) is zlib's inflate. ISA-L's inflate (``isal``) is the faster of the two, and
PNG's row filters are undone by a compiled loop for each filter, since writers choose them
differently: OpenCV's default is Sub on every row, libpng's own choice (Open3D's writer) mixes
all five. Up is vectorised; Paeth, the slowest to undo, is split into a vectorised part and a
short serial chain.
A PNG of another kind (interlaced, 8-bit, colour, an unknown critical chunk) is left to OpenCV,
and so is one that does not decode here, so that its error is OpenCV's.
"""

from __future__ import annotations

import struct

import numpy as np
from isal import isal_zlib
from numba import int16, int32, njit, uint8, uint16, uint32, uint64

SIGNATURE = b"\x89PNG\r\n\x1a\n"
# chunks whose meaning changes the pixels; any other critical chunk is left to OpenCV
_KNOWN_CRITICAL = {b"IHDR", b"IDAT", b"IEND"}
# deflate's largest expansion: 258 bytes from a 2-bit code, about 1032 to 1
DEFLATE_MAX_RATIO = 1040


def decode_depth_png(data):
    """A 16-bit grey PNG's pixels (height, width) as native uint16, or None when ``data`` is not
    such a PNG (non-interlaced, one channel, 16 bits) or does not decode: the caller then reads it
    another way."""
    if len(data) < 8 + 25 or data[:8] != SIGNATURE:  # the signature and an IHDR chunk
        return None
    view = memoryview(data)
    pos, header, idat = 8, None, []
    while pos + 12 <= len(data):
        length, kind = struct.unpack_from(">I4s", data, pos)
        end = pos + 12 + length
        if end > len(data):
            return None
        if kind == b"IHDR":
            if length != 13:
                return None
            header = struct.unpack_from(">IIBBBBB", data, pos + 8)
        elif kind == b"IDAT":
            idat.append(view[pos + 8:pos + 8 + length])
        elif kind == b"IEND":
            break
        elif kind[0] < 97 and kind not in _KNOWN_CRITICAL:  # upper-case first letter: critical
            return None
        pos = end
    else:
        return None  # no IEND: cut short
    if header is None or not idat:
        return None
    width, height, bits, colour, compression, filtering, interlace = header
    if (bits, colour, compression, filtering, interlace) != (16, 0, 0, 0, 0) or not width or not height:
        return None
    expected = height * (1 + 2 * width)
    if expected > DEFLATE_MAX_RATIO * len(data):
        return None  # a header no stream this long can fill (and no buffer to allocate for it)
    try:
        raw = isal_zlib.decompress(b"".join(idat), bufsize=expected)
    except isal_zlib.error:
        return None
    if len(raw) != expected:
        return None
    rows = np.empty((height, 2 * width), np.uint8)
    if not _unfilter16(np.frombuffer(raw, np.uint8), rows):
        return None
    return rows.view(">u2").astype(np.uint16)


@njit(cache=True, nogil=True)
def _unfilter16(raw, rows):
    """Undo PNG's per-row filters (None, Sub, Up, Average, Paeth) of ``raw``, each row led by its
    filter's byte, into ``rows`` (height, bytes per row): the file's bytes, so 16-bit samples stay
    big-endian. False on an unknown filter type.

    A filter works byte by byte, its left neighbour two bytes back (two bytes a pixel): each row
    is two independent chains, high bytes and low bytes. Indices are unsigned so that numba
    leaves out its negative-index wrap, which would otherwise double each step of a chain."""
    height, n = rows.shape
    zero = np.zeros(n, np.uint8)
    # the Paeth predictor's thresholds, one row at a time
    low1, span, mid, bytes3 = (np.empty(n, np.int16), np.empty(n, np.int16), np.empty(n, np.int16),
                              np.empty(n, np.uint32))
    for y in range(height):
        start = y * (n + 1)
        kind = raw[start]
        line = raw[start + 1:start + 1 + n]
        above = rows[y - 1] if y else zero
        out = rows[y]
        if kind == 0:
            for i in range(n):
                out[i] = line[i]
        elif kind == 1:
            _sub(line, out)
        elif kind == 2:
            _up(line, above, out)
        elif kind == 3:
            _average(line, above, out)
        elif kind == 4:
            _paeth_thresholds(line, above, low1, span, mid, bytes3)
            _paeth(low1, span, mid, bytes3, out)
        else:
            return False
    return True


@njit(cache=True, nogil=True)
def _sub(line, out):
    n = uint64(len(line))
    high = low = uint8(0)  # the left bytes stay in registers: a load of the byte just stored waits on it
    i = uint64(0)
    while i < n:
        high = uint8(line[i] + high)
        low = uint8(line[i + uint64(1)] + low)
        out[i], out[i + uint64(1)] = high, low
        i += uint64(2)


@njit(cache=True, nogil=True)
def _up(line, above, out):
    for i in range(len(line)):  # no chain: vectorised
        out[i] = line[i] + above[i]


@njit(cache=True, nogil=True)
def _average(line, above, out):
    n = uint64(len(line))
    high = low = uint16(0)
    i = uint64(0)
    while i < n:
        j = i + uint64(1)
        high = uint16(uint8(line[i] + ((high + above[i]) >> 1)))
        low = uint16(uint8(line[j] + ((low + above[j]) >> 1)))
        out[i], out[j] = high, low
        i += uint64(2)


@njit(cache=True, nogil=True)
def _paeth_thresholds(line, above, low1, span, mid, bytes3):
    """Paeth's choice for each byte of a row as thresholds on its left neighbour ``a``, from the
    row above alone: this part has no chain and runs vectorised, and :func:`_paeth`'s serial
    chain is left with two comparisons a byte.

    With ``b`` above and ``c`` above-left, Paeth predicts ``a`` unless ``a`` lies strictly
    between ``b`` and ``3c - 2b``; inside, it predicts whichever of ``b`` and ``c`` lies on
    ``a``'s side of ``(3c - b) / 2``, and ``b`` at that point (the specification breaks ties
    a, then b, then c). Per byte: ``low1``, the interval's lowest inner value; ``span``, its
    count of inner values (``a - low1`` taken unsigned is below it exactly inside); ``mid``,
    the first inner value whose prediction is the upper one of ``b`` and ``c``; ``bytes3``, the
    filtered byte itself, then the byte it decodes to below ``mid`` and from ``mid`` on."""
    for k in range(len(line)):  # int16 throughout (numba widens int16 arithmetic to int64)
        i = uint64(k)
        b = int16(above[i])
        c = int16(above[i - uint64(2)]) if k >= 2 else int16(0)
        f = int16(line[i])
        rising = b >= c
        far = int16(int16(3) * c - int16(2) * b)
        low = far if rising else b
        high = b if rising else far
        three = int16(int16(3) * c - b)
        predict_low = c if rising else b
        predict_high = b if rising else c
        low1[i] = low + int16(1)
        span[i] = max(int16(high - low - int16(1)), int16(0))
        mid[i] = int16((three + int16(1)) >> 1) if rising else int16((three >> 1) + int16(1))
        bytes3[i] = uint32(f | ((f + predict_low) & 255) << 8 | ((f + predict_high) & 255) << 16)


@njit(cache=True, nogil=True)
def _paeth(low1, span, mid, bytes3, out):
    """Paeth's serial part, on a row's thresholds from :func:`_paeth_thresholds`: the high and
    the low bytes' chains side by side. What a step may decode to comes from one load, so that
    the compiler keeps both selects conditional moves (a select with a load of its own becomes
    a branch, which depth noise mispredicts)."""
    n = uint64(len(out))
    a_high = a_low = int32(0)
    i = uint64(0)
    while i < n:
        s = int32(bytes3[i])
        inside = ((s >> 8) & 255) if a_high < int32(mid[i]) else (s >> 16)
        a_high = ((s + a_high) & 255) if uint32(a_high - int32(low1[i])) >= uint32(span[i]) else inside
        out[i] = a_high
        j = i + uint64(1)
        s = int32(bytes3[j])
        inside = ((s >> 8) & 255) if a_low < int32(mid[j]) else (s >> 16)
        a_low = ((s + a_low) & 255) if uint32(a_low - int32(low1[j])) >= uint32(span[j]) else inside
        out[j] = a_low
        i += uint64(2)
