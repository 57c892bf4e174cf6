import json

import cv2
import numpy as np
import open3d as o3d
import pytest

from o3dtrack.errors import RecordingError
from o3dtrack.io.recording import Recording, RecordingWriter
from o3dtrack.sim.camera import d435_K

W, H = 64, 48


def write_recording(path, rng, n=5, *, log=True, background=False):
    K = d435_K(W, H, fx=40.0)
    frames = []
    with RecordingWriter(path, K, W, H, fps=6.0, device_name="test", background=background) as w:
        for i in range(n):
            # smooth, with a different content per channel, so JPEG keeps it and RGB order shows
            yy, xx = np.mgrid[0:H, 0:W]
            color = np.stack([xx * 4, yy * 5, np.full_like(xx, 30 + 10 * i)], -1).astype(np.uint8)
            depth = rng.integers(0, 3000, (H, W), dtype=np.uint16)
            mask = np.where(rng.random((H, W)) < 0.2, 255, 0).astype(np.uint8)
            w.write_frame(color, depth, 0.5 + i / 6.0, mask=mask)
            frames.append((color, depth, mask))
        if log:
            for t in np.arange(0.0, 1.3, 0.2):
                w.write_state(t, [90 + 10 * t, 45 - 5 * t, 30 + 2 * t])
        w.write_camera_pose(np.eye(4))
    return K, frames


@pytest.mark.parametrize("background", [False, True])
def test_round_trip(tmp_path, rng, background):
    K, frames = write_recording(tmp_path / "rec", rng, background=background)
    rec = Recording(tmp_path / "rec")
    assert len(rec) == 5
    np.testing.assert_allclose(rec.K, K)
    np.testing.assert_allclose(rec.timestamps, 0.5 + np.arange(5) / 6.0, atol=1e-6)
    for frame, (color, depth, mask) in zip(rec, frames):
        np.testing.assert_array_equal(frame.depth, depth)  # PNG is lossless
        np.testing.assert_array_equal(frame.mask, mask)
        assert np.abs(frame.color.astype(int) - color).mean() < 3  # JPEG is lossy
        rgbd = frame.rgbd
        assert isinstance(rgbd, o3d.t.geometry.RGBDImage)
        assert rgbd.depth.rows == H and rgbd.depth.columns == W
    np.testing.assert_array_equal(rec.cam2robot, np.eye(4))


def test_open3d_reads_what_we_write(tmp_path, rng):
    K, frames = write_recording(tmp_path / "rec", rng)
    intrinsic = o3d.io.read_pinhole_camera_intrinsic(str(tmp_path / "rec" / "intrinsic.json"))
    assert (intrinsic.width, intrinsic.height) == (W, H)
    np.testing.assert_allclose(intrinsic.intrinsic_matrix, K)
    depth = np.asarray(o3d.io.read_image(str(tmp_path / "rec" / "depth" / "00003.png")))
    np.testing.assert_array_equal(depth, frames[3][1])
    color = np.asarray(o3d.io.read_image(str(tmp_path / "rec" / "color" / "00003.jpg")))
    assert color.shape == (H, W, 3)


def test_state_interpolation_and_span(tmp_path, rng):
    write_recording(tmp_path / "rec", rng)
    rec = Recording(tmp_path / "rec")
    angles, inside = rec.state_at(np.array([0.1, 0.55, 1.2, 1.25, 2.0]))
    np.testing.assert_array_equal(inside, [True, True, True, False, False])
    np.testing.assert_allclose(angles[:3, 0], 90 + 10 * np.array([0.1, 0.55, 1.2]), atol=1e-3)
    np.testing.assert_allclose(angles[:3, 2], 30 + 2 * np.array([0.1, 0.55, 1.2]), atol=1e-3)
    assert np.isnan(angles[3:]).all()


def test_timestamps_from_fps_without_frames_csv(tmp_path, rng):
    write_recording(tmp_path / "rec", rng, log=False)
    (tmp_path / "rec" / "frames.csv").unlink()
    rec = Recording(tmp_path / "rec")
    np.testing.assert_allclose(rec.timestamps, np.arange(5) / 6.0)
    with pytest.raises(RecordingError, match="robot_state.csv: no robot log"):
        rec.state_at()


def test_missing_folder(tmp_path):
    with pytest.raises(RecordingError, match="recording folder not found"):
        Recording(tmp_path / "nowhere")


def test_missing_depth_folder(tmp_path, rng):
    write_recording(tmp_path / "rec", rng)
    for f in (tmp_path / "rec" / "depth").iterdir():
        f.unlink()
    (tmp_path / "rec" / "depth").rmdir()
    with pytest.raises(RecordingError, match=r"depth: folder missing"):
        Recording(tmp_path / "rec")


def test_mis_sized_and_unreadable_images(tmp_path, rng):
    write_recording(tmp_path / "rec", rng)
    path = tmp_path / "rec" / "depth" / "00002.png"
    cv2.imwrite(str(path), np.zeros((10, 10), np.uint16))
    rec = Recording(tmp_path / "rec")
    with pytest.raises(RecordingError, match=r"00002\.png: image is 10x10, expected 64x48"):
        rec.frame(2)
    path.write_bytes(b"not a png")
    with pytest.raises(RecordingError, match=r"00002\.png: unreadable image"):
        rec.frame(2)
    rec.frame(1)  # the others still read


def test_non_monotonic_timestamps(tmp_path, rng):
    write_recording(tmp_path / "rec", rng)
    csv_path = tmp_path / "rec" / "frames.csv"
    rows = csv_path.read_text().splitlines()
    rows[3] = "2,0.1"
    csv_path.write_text("\n".join(rows) + "\n")
    with pytest.raises(RecordingError, match=r"frames\.csv: timestamps not increasing at row 2"):
        Recording(tmp_path / "rec")


def test_csv_missing_columns(tmp_path, rng):
    write_recording(tmp_path / "rec", rng)
    state = tmp_path / "rec" / "robot_state.csv"
    state.write_text("timestamp_s,alpha0_deg,alpha1_deg\n0,1,2\n1,2,3\n")
    # tracking needs no robot log, so a bad one is an error only where the log is used
    rec = Recording(tmp_path / "rec")
    with pytest.raises(RecordingError, match=r"robot_state\.csv: missing columns alpha2_deg"):
        rec.state_at()


def test_bad_intrinsic_json(tmp_path, rng):
    write_recording(tmp_path / "rec", rng)
    meta = tmp_path / "rec" / "intrinsic.json"
    data = json.loads(meta.read_text())
    del data["intrinsic_matrix"]
    meta.write_text(json.dumps(data))
    with pytest.raises(RecordingError, match=r"intrinsic\.json: missing keys intrinsic_matrix"):
        Recording(tmp_path / "rec")
    meta.write_text("{")
    with pytest.raises(RecordingError, match=r"intrinsic\.json: not valid JSON"):
        Recording(tmp_path / "rec")


def test_writer_refuses_non_empty_folder_and_bad_frames(tmp_path, rng):
    write_recording(tmp_path / "rec", rng)
    with pytest.raises(RecordingError, match="not empty"):
        RecordingWriter(tmp_path / "rec", np.eye(3), W, H)
    with RecordingWriter(tmp_path / "new", d435_K(W, H), W, H) as w:
        with pytest.raises(ValueError, match="Expected depth of shape"):
            w.write_frame(np.zeros((H, W, 3), np.uint8), np.zeros((H, W), np.float32), 0.0)
        w.write_frame(np.zeros((H, W, 3), np.uint8), np.zeros((H, W), np.uint16), 1.0)
        with pytest.raises(ValueError, match="timestamps must increase"):
            w.write_frame(np.zeros((H, W, 3), np.uint8), np.zeros((H, W), np.uint16), 1.0)
    assert len(Recording(tmp_path / "new")) == 1


def test_a_frame_read_for_tracking_carries_its_grey_at_half_size(tmp_path, rng):
    """Read without its colour, a frame has the grey level decoded at half size from the JPEG:
    what the colour image gives, converted and area-averaged, to within JPEG's rounding."""
    write_recording(tmp_path / "rec", rng)
    rec = Recording(tmp_path / "rec")
    full, grey_only = rec.frame(2), rec.frame(2, mask=False, color=False)
    assert grey_only.color is None and grey_only.mask is None
    np.testing.assert_array_equal(grey_only.depth, full.depth)
    assert grey_only.grey.shape == (H // 2, W // 2)
    from_colour = full.grey_image((W // 2, H // 2))
    assert grey_only.grey_image((W // 2, H // 2)) is grey_only.grey
    assert np.abs(grey_only.grey.astype(int) - from_colour).mean() < 1.5
    quarter = grey_only.grey_image((W // 4, H // 4))
    assert quarter.shape == (H // 4, W // 4)
    assert np.abs(quarter.astype(int) - full.grey_image((W // 4, H // 4))).mean() < 1.5


def test_frames_read_ahead_come_in_order_and_stop_with_the_reader(rig_runs):
    from o3dtrack.io.sources import FolderSource, read_ahead

    ahead = [f.index for f in FolderSource(rig_runs / "test" / "left")]
    plain = [f.index for f in FolderSource(rig_runs / "test" / "left", read_ahead=0)]
    assert ahead == plain == list(range(12))

    def failing():
        yield 1
        yield 2
        raise RecordingError("disk gone")

    got = []
    with pytest.raises(RecordingError, match="disk gone"):
        for item in read_ahead(failing(), 1):
            got.append(item)
    assert got == [1, 2]

    stopped = []

    def endless():
        try:
            i = 0
            while True:
                yield i
                i += 1
        finally:
            stopped.append(True)

    stream = read_ahead(endless(), 2)
    assert [next(stream) for _ in range(5)] == [0, 1, 2, 3, 4]
    stream.close()  # the consumer stops early: so does the reader
    assert stopped == [True]


def test_a_paced_source_drops_what_a_slow_consumer_cannot_take(tmp_path, rng):
    """Frames at a camera's pace into a one-frame queue: a consumer that keeps up takes them all,
    one that needs 2.5 frame intervals a frame sees most of them dropped, and the motion plays
    forward then back."""
    import time

    from o3dtrack.io.sources import PacedSource

    write_recording(tmp_path / "rec", rng)
    frames = list(Recording(tmp_path / "rec"))
    assert [PacedSource(frames, 10, 1)._frame(k).index for k in range(10)] == [0, 1, 2, 3, 4, 3,
                                                                             2, 1, 0, 1]
    fast = PacedSource(frames, 40, 1.0)
    taken = [f.index for f in fast]
    assert fast.offered == 40 and taken == sorted(taken)
    assert fast.dropped <= 2 and len(taken) + fast.dropped == 40
    slow = PacedSource(frames, 40, 1.0)
    count = 0
    for _ in slow:
        time.sleep(2.5 / 40)
        count += 1
    assert slow.offered == 40 and count + slow.dropped == 40
    assert 8 <= count <= 20
    assert min(slow.busy_s) >= 2.5 / 40
    # the consumer's slowness is its own, not a host stall: the clock kept its time
    assert slow.dropped_late <= 2 and slow.clock_late_s < 0.02


def test_a_camera_queue_holds_the_frames_a_slow_fit_would_drop(tmp_path, rng):
    """A consumer that is quick but for a slow frame now and then (a fit restarting): through a
    one-frame queue the frames offered while it is slow are dropped; through a queue of four
    every frame is taken, in order, each carrying when it arrived, and the wait shows in its
    time from arrival."""
    import time

    from o3dtrack.io.sources import PacedSource

    write_recording(tmp_path / "rec", rng)
    frames = list(Recording(tmp_path / "rec"))
    fps = 40

    def consume(source):
        taken = []
        for frame in source:
            taken.append(frame)
            # a fit of 2.5 intervals every tenth frame, a quarter interval otherwise
            time.sleep((2.5 if frame.index % 10 == 5 else 0.25) / fps)
        return taken

    newest = PacedSource(frames, fps, 1.0, queue=1)
    consume(newest)
    held = PacedSource(frames, fps, 1.0, queue=4)
    taken = consume(held)
    assert newest.offered == held.offered == fps
    assert newest.dropped >= 4  # the frames offered while each slow fit ran, but the newest
    assert held.dropped == 0 and [f.index for f in taken] == list(range(fps))
    arrivals = np.array([f.arrived for f in taken])
    assert np.allclose(np.diff(arrivals), 1 / fps, atol=0.01)
    # a frame offered while a slow fit ran waited for it: its time from arrival is longer
    assert max(held.busy_s) > 1.5 / fps and np.median(held.busy_s) < 0.6 / fps


def test_a_looped_source_plays_as_long_as_asked(tmp_path, rng):
    """A soak run's stream: as many frames as asked, each its own index and time, the
    recording's frames forward then back."""
    from o3dtrack.io.sources import LoopSource

    write_recording(tmp_path / "rec", rng)
    frames = list(Recording(tmp_path / "rec"))
    played = list(LoopSource(frames, 23, fps=10))
    assert [f.index for f in played] == list(range(23))
    np.testing.assert_allclose([f.timestamp for f in played], np.arange(23) / 10)
    n = len(frames)
    order = list(range(n)) + list(range(n - 2, 0, -1))
    for k, f in enumerate(played):
        np.testing.assert_array_equal(f.depth, frames[order[k % len(order)]].depth)
