import struct
import zlib

import cv2
import numpy as np
import pytest

from o3dtrack.errors import RecordingError
from o3dtrack.io.png import decode_depth_png
from o3dtrack.io.recording import Recording, RecordingWriter
from o3dtrack.sim.camera import d435_K


def _paeth(a, b, c):
    p = a + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    return np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))


def _filtered(rows, kinds):
    """PNG's filters written out by the book, on the big-endian bytes of each row, two bytes a
    pixel: what an encoder stores."""
    data = rows.astype(">u2").view(np.uint8).reshape(len(rows), -1).astype(np.int64)
    out = []
    for y, kind in enumerate(kinds):
        x = data[y]
        a = np.concatenate([[0, 0], x[:-2]])
        b = data[y - 1] if y else np.zeros_like(x)
        c = np.concatenate([[0, 0], b[:-2]])
        predictor = _predictor(kind, a, b, c)
        out.append(bytes([kind]) + ((x - predictor) % 256).astype(np.uint8).tobytes())
    return b"".join(out)


def _predictor(kind, a, b, c):
    if kind == 1:
        return a
    if kind == 2:
        return b
    if kind == 3:
        return (a + b) // 2
    if kind == 4:
        return _paeth(a, b, c)
    return 0  # None, or a type no decoder knows


def _chunk(kind, body):
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def _png(depth, kinds, *, idat_parts=3, bits=16, extra=b"", level=6):
    height, width = depth.shape
    stream = zlib.compress(_filtered(depth, kinds), level)
    cut = np.linspace(0, len(stream), idat_parts + 1).astype(int)
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, bits, 0, 0, 0, 0))
            + extra + b"".join(_chunk(b"IDAT", stream[i:j]) for i, j in zip(cut[:-1], cut[1:]))
            + _chunk(b"IEND", b""))


@pytest.fixture
def depth(rng):
    # smooth rows with steps and holes, so that every filter has carries in both bytes
    yy, xx = np.mgrid[0:37, 0:53]
    d = 700 + 300 * np.sin(xx / 7.0) + 150 * np.cos(yy / 5.0) + rng.normal(0, 40, xx.shape)
    d[rng.random(d.shape) < 0.1] = 0
    d[5, :] = 65535
    return np.clip(d, 0, 65535).astype(np.uint16)


def test_every_png_row_filter_decodes_to_the_pixels_opencv_reads(depth):
    kinds = np.arange(len(depth)) % 5  # None, Sub, Up, Average, Paeth, in turn
    data = _png(depth, kinds)
    reference = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(reference, depth)  # the test's encoder is right
    decoded = decode_depth_png(data)
    assert decoded.dtype == np.uint16
    np.testing.assert_array_equal(decoded, depth)
    # each filter alone, so that a filter's row following its own kind is covered too
    for kind in range(5):
        np.testing.assert_array_equal(decode_depth_png(_png(depth, [kind] * len(depth))), depth)


def test_what_is_not_a_plain_16_bit_grey_png_is_left_to_opencv(depth):
    kinds = [1] * len(depth)
    good = _png(depth, kinds)
    assert decode_depth_png(good[:-30]) is None  # cut short
    broken = bytearray(good)
    broken[60] ^= 0xFF  # inside the deflate stream: its checksum fails or it does not inflate
    assert decode_depth_png(bytes(broken)) is None
    assert decode_depth_png(_png(depth, [7] * len(depth))) is None  # no such filter
    assert decode_depth_png(_png(depth, kinds, bits=8)) is None
    assert decode_depth_png(_png(depth, kinds, extra=_chunk(b"XXXX", b"1"))) is None  # unknown, critical
    # an ancillary chunk changes nothing
    np.testing.assert_array_equal(decode_depth_png(_png(depth, kinds, extra=_chunk(b"tEXt", b"a\0b"))),
                                  depth)
    assert decode_depth_png(b"not a png") is None


def test_a_recordings_depth_reads_as_written_whichever_decoder_reads_it(tmp_path, depth):
    H, W = depth.shape
    frames = [np.roll(depth, 3 * i, axis=1) for i in range(3)]
    with RecordingWriter(tmp_path / "rec", d435_K(W, H, fx=40.0), W, H, fps=6.0) as writer:
        for i, d in enumerate(frames):
            writer.write_frame(np.zeros((H, W, 3), np.uint8), d, 0.5 + i / 6.0)
    rec = Recording(tmp_path / "rec")
    for i, d in enumerate(frames):
        np.testing.assert_array_equal(rec.frame(i).depth, d)
    path = tmp_path / "rec" / "depth" / "00001.png"
    data = path.read_bytes()
    assert decode_depth_png(data) is not None  # the writer's PNGs take the fast path
    # one written by another encoder, with another filter, reads the same
    path.write_bytes(_png(frames[1], [4] * H))
    np.testing.assert_array_equal(rec.frame(1).depth, frames[1])
    # a depth PNG cut short is an unreadable image, and the other frames still read
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(RecordingError, match=r"00001\.png: unreadable image"):
        rec.frame(1)
    np.testing.assert_array_equal(rec.frame(2).depth, frames[2])


def test_a_header_larger_than_its_stream_could_fill_is_not_allocated(depth):
    data = bytearray(_png(depth, [1] * len(depth)))
    data[16:24] = struct.pack(">II", 1 << 20, 1 << 20)  # IHDR's width and height: a 2 TB image
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(data[12:29])))
    assert decode_depth_png(bytes(data)) is None


def _scene(rng, height, width):
    """Depth like a sensor's: smooth surfaces, noise, holes and saturated pixels, so that every
    filter carries in both bytes and an adaptive writer picks several filters."""
    yy, xx = np.mgrid[0:height, 0:width]
    d = 900 + 400 * np.sin(xx / 9.0) + 200 * np.cos(yy / 4.0) + rng.normal(0, 25, xx.shape)
    d[rng.random(d.shape) < 0.08] = 0
    d[rng.random(d.shape) < 0.01] = 65535
    return np.clip(d, 0, 65535).astype(np.uint16)


def _opencv(filters=None):
    params = [] if filters is None else [cv2.IMWRITE_PNG_FILTER, filters]
    return lambda depth: cv2.imencode(".png", depth, params)[1].tobytes()


def _open3d(depth, tmp_path):
    o3d = pytest.importorskip("open3d")
    path = tmp_path / "open3d.png"
    assert o3d.t.io.write_image(str(path), o3d.t.geometry.Image(depth))
    return path.read_bytes()


WRITERS = {
    "opencv": _opencv(),
    **{f"opencv {name}": _opencv(getattr(cv2, f"IMWRITE_PNG_FILTER_{name.upper()}"))
       for name in ("none", "sub", "up", "avg", "paeth")},
    "opencv adaptive": _opencv(cv2.IMWRITE_PNG_ALL_FILTERS),
    "ours, five filters in turn": lambda depth: _png(depth, np.arange(len(depth)) % 5),
}


@pytest.mark.parametrize("width", [1, 2, 3, 53, 641])
@pytest.mark.parametrize("writer", [*WRITERS, "open3d"])
def test_pngs_of_every_writer_decode_to_the_pixels_opencv_reads(rng, tmp_path, writer, width):
    depth = _scene(rng, 29, width)
    data = _open3d(depth, tmp_path) if writer == "open3d" else WRITERS[writer](depth)
    reference = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(reference, depth)
    decoded = decode_depth_png(data)
    assert decoded is not None and decoded.dtype == np.uint16  # the fast path took it
    np.testing.assert_array_equal(decoded, depth)


def test_the_writers_of_the_test_above_use_every_filter(rng, tmp_path):
    used = set()
    for writer in WRITERS.values():
        used |= set(_row_filters(writer(_scene(rng, 29, 53))))
    used |= set(_row_filters(_open3d(_scene(rng, 29, 53), tmp_path)))
    assert used == {0, 1, 2, 3, 4}


def _row_filters(data):
    """Each row's filter type of a non-interlaced 16-bit grey PNG."""
    pos, idat = 8, []
    while pos < len(data):
        length, kind = struct.unpack_from(">I4s", data, pos)
        if kind == b"IHDR":
            width, height = struct.unpack_from(">II", data, pos + 8)
        elif kind == b"IDAT":
            idat.append(data[pos + 8:pos + 8 + length])
        pos += 12 + length
    raw = zlib.decompress(b"".join(idat))
    return [raw[y * (2 * width + 1)] for y in range(height)]


def test_paeth_rows_decode_exactly_for_every_left_above_and_above_left_byte():
    """All 256**3 neighbourhoods (a, b, c) of a byte: the row above holds every (c, b) pair of
    bytes side by side in both bytes of its pixels, the row below decodes to one constant ``a``
    in its high bytes and another in its low bytes, Paeth-filtered."""
    pairs = np.stack(np.meshgrid(np.arange(256), np.arange(256), indexing="ij"), -1).reshape(-1)
    above = (pairs * 257).astype(np.uint16)  # (c, b), (c, b), ... in both bytes
    for a in range(128):
        below = np.full_like(above, (a << 8) | (255 - a))
        image = np.stack([above, below])
        np.testing.assert_array_equal(decode_depth_png(_png(image, [0, 4], level=1)), image)
