import struct
import zlib

import numpy as np
import pytest

from o3dtrack.errors import RecordingError
from o3dtrack.io.png import decode_depth_png
from o3dtrack.io.pngwriters import PNG_WRITERS, rewrite_pngs
from o3dtrack.io.recording import Recording, RecordingWriter
from o3dtrack.sim.camera import d435_K

W, H = 53, 31  # an odd width: rows of 107 bytes


def _recording(path, rng, n=3):
    """A small recording with PNG colour, masks, a robot log and a camera pose: every kind of
    file a rewrite copies or re-encodes."""
    yy, xx = np.mgrid[0:H, 0:W]
    with RecordingWriter(path, d435_K(W, H, fx=40.0), W, H, fps=6.0, color_format=".png") as w:
        for i in range(n):
            color = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
            color[..., 0] = 40 * i  # a channel of its own per frame: RGB order shows
            depth = (900 + 300 * np.sin(xx / 7.0 + i) + rng.normal(0, 20, (H, W))).astype(np.uint16)
            depth[rng.random((H, W)) < 0.1] = 0
            mask = np.where(rng.random((H, W)) < 0.2, 255, 0).astype(np.uint8)
            w.write_frame(color, depth, 0.5 + i / 6.0, mask=mask)
        w.write_state(0.4, [90.0, 45.0, 30.0])
        w.write_state(1.0, [95.0, 40.0, 35.0])
        w.write_camera_pose(np.eye(4))


def _row_filters(data):
    pos, idat = 8, []
    while pos < len(data):
        length, kind = struct.unpack_from(">I4s", data, pos)
        if kind == b"IDAT":
            idat.append(data[pos + 8:pos + 8 + length])
        pos += 12 + length
    raw = zlib.decompress(b"".join(idat))
    return {raw[y * (2 * W + 1)] for y in range(H)}


@pytest.mark.parametrize("writer", list(PNG_WRITERS))
def test_a_rewritten_recording_holds_the_same_frames_and_files(tmp_path, rng, writer):
    if writer == "open3d":
        pytest.importorskip("open3d")
    _recording(tmp_path / "ours", rng)
    assert rewrite_pngs(tmp_path / "ours", tmp_path / writer, writer) == 3 * 3
    ours, theirs = Recording(tmp_path / "ours"), Recording(tmp_path / writer)
    for i in range(len(ours)):
        a, b = ours.frame(i), theirs.frame(i)
        for field in ("color", "depth", "mask"):
            np.testing.assert_array_equal(getattr(b, field), getattr(a, field))
    for name in ("intrinsic.json", "frames.csv", "robot_state.csv", "camera_pose.json"):
        assert (tmp_path / writer / name).read_bytes() == (tmp_path / "ours" / name).read_bytes()
    depth = (tmp_path / writer / "depth" / "00001.png").read_bytes()
    assert decode_depth_png(depth) is not None  # the fast path reads every writer's depth
    if writer == "paeth":
        assert _row_filters(depth) == {4}
    if writer == "open3d":  # libpng's own choice: several filters, another file
        assert len(_row_filters(depth)) > 1
        assert depth != (tmp_path / "ours" / "depth" / "00001.png").read_bytes()


@pytest.mark.parametrize("writer", ["opencv", "paeth", "open3d"])
def test_a_damaged_depth_png_of_any_writer_is_one_line_and_the_others_read(tmp_path, rng, writer):
    if writer == "open3d":
        pytest.importorskip("open3d")
    _recording(tmp_path / "ours", rng)
    rewrite_pngs(tmp_path / "ours", tmp_path / writer, writer)
    rec = Recording(tmp_path / writer)
    path = rec.depth_files[1]
    good = path.read_bytes()
    flipped = bytearray(good)
    flipped[len(good) // 2] ^= 0xFF  # inside the deflate stream
    for damaged in (good[: len(good) // 2], bytes(flipped)):
        assert decode_depth_png(damaged) is None  # left to OpenCV
        path.write_bytes(damaged)
        with pytest.raises(RecordingError) as info:
            rec.frame(1)
        message = str(info.value)
        assert message.startswith(f"{path}: ") and "\n" not in message
        np.testing.assert_array_equal(rec.frame(2).depth, Recording(tmp_path / "ours").frame(2).depth)


def test_a_rewrite_refuses_a_full_target_an_unknown_writer_and_a_non_recording(tmp_path, rng):
    _recording(tmp_path / "ours", rng)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    with pytest.raises(RecordingError, match="not empty"):
        rewrite_pngs(tmp_path / "ours", tmp_path / "full")
    assert (tmp_path / "full" / "keep.txt").read_text() == "mine"
    with pytest.raises(ValueError, match="opencv, open3d, paeth"):
        rewrite_pngs(tmp_path / "ours", tmp_path / "new", "pillow")
    with pytest.raises(RecordingError, match="not found"):
        rewrite_pngs(tmp_path / "missing", tmp_path / "new")
    assert not (tmp_path / "new").exists()
