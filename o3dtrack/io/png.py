"""Depth PNGs decoded fast.

A recording's depth PNG (16-bit grey) is most of a frame's read, and most of libpng's time
(through OpenCV) is zlib's inflate. ISA-L's inflate (``isal``) is the faster of the two, and
undoing PNG's row filters is one compiled loop.
A PNG of another kind (interlaced, 8-bit, colour, an unknown critical chunk) is left to OpenCV,
and so is one that does not decode here, so that its error is OpenCV's.
"""

from __future__ import annotations

import struct

import numpy as np
from isal import isal_zlib
from numba import njit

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
    out = np.empty((height, width), np.uint16)
    if not _unfilter16(np.frombuffer(raw, np.uint8), out):
        return None
    return out


@njit(cache=True, nogil=True)
def _unfilter16(raw, out):
    """Undo PNG's per-row filters (None, Sub, Up, Average, Paeth) of ``raw``, 16-bit big-endian
    samples with each row led by its filter's byte, into ``out`` (height, width), native. False
    on an unknown filter type. A filter works byte by byte, so each sample's high and low bytes
    are carried apart; the left neighbours stay in locals (read back from the row just written,
    each byte would wait on that store)."""
    height, width = out.shape
    for y in range(height):
        src = y * (2 * width + 1) + 1
        kind = raw[src - 1]
        if kind == 0:
            for x in range(width):
                out[y, x] = (np.int64(raw[src + 2 * x]) << 8) | raw[src + 2 * x + 1]
        elif kind == 1:
            hi = lo = 0
            for x in range(width):
                hi = (raw[src + 2 * x] + hi) & 255
                lo = (raw[src + 2 * x + 1] + lo) & 255
                out[y, x] = (hi << 8) | lo
        elif kind == 2:
            for x in range(width):
                b = out[y - 1, x] if y else 0
                hi = (raw[src + 2 * x] + (b >> 8)) & 255
                lo = (raw[src + 2 * x + 1] + (b & 255)) & 255
                out[y, x] = (hi << 8) | lo
        elif kind == 3:
            hi = lo = 0
            for x in range(width):
                b = out[y - 1, x] if y else 0
                hi = (raw[src + 2 * x] + ((hi + (b >> 8)) >> 1)) & 255
                lo = (raw[src + 2 * x + 1] + ((lo + (b & 255)) >> 1)) & 255
                out[y, x] = (hi << 8) | lo
        elif kind == 4:
            hi = lo = c_hi = c_lo = 0
            for x in range(width):
                b = out[y - 1, x] if y else 0
                b_hi, b_lo = b >> 8, b & 255
                hi = (raw[src + 2 * x] + _paeth(hi, b_hi, c_hi)) & 255
                lo = (raw[src + 2 * x + 1] + _paeth(lo, b_lo, c_lo)) & 255
                out[y, x] = (hi << 8) | lo
                c_hi, c_lo = b_hi, b_lo
        else:
            return False
    return True


@njit(cache=True, nogil=True, inline="always")
def _paeth(a, b, c):
    pa, pb, pc = abs(b - c), abs(a - c), abs(a + b - 2 * c)
    if pa <= pb and pa <= pc:
        return a
    if pb <= pc:
        return b
    return c
