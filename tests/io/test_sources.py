"""Frame sources: a .db3 written and played back through the real RealSense SDK, bad inputs."""

import json

import numpy as np
import pytest

from o3dtrack.errors import SourceError
from o3dtrack.io.recording import Recording
from o3dtrack.io.sources import BadFrame, FolderSource, open_source

from conftest import run_cli

pytest.importorskip("pyrealsense2")


@pytest.fixture(scope="module")
def db3(rig_runs, tmp_path_factory):
    from o3dtrack.io.sources import write_db3

    path = tmp_path_factory.mktemp("db3") / "test-left.db3"
    write_db3(path, Recording(rig_runs / "test" / "left"))
    return path


def test_db3_plays_back_the_frames_recorded(rig_runs, db3):
    rec = Recording(rig_runs / "test" / "left")
    with open_source(db3) as source:
        frames = list(source)
        assert source.ended is None
    assert len(frames) == len(rec)
    for frame in frames:
        truth = rec.frame(frame.index)
        np.testing.assert_array_equal(frame.depth, truth.depth)
        np.testing.assert_array_equal(frame.color, truth.color)
        np.testing.assert_allclose(frame.K, rec.K, atol=1e-4)
        assert frame.depth_scale == rec.depth_scale
        assert abs(frame.timestamp - truth.timestamp) < 1e-6


def test_a_camera_queue_delivers_the_sdks_framesets_whole_and_in_order(rig_runs, db3):
    """A live camera's path through the SDK: the pipeline delivers into a frame queue
    (``rs.frame_queue``, here from a .db3 played at its own pace as a camera streams), and the
    framesets come out whole, in order, each with a host arrival time no later than its taking."""
    import time

    import pyrealsense2 as rs

    from o3dtrack.io.sources import _PipelineSource

    class Replay(_PipelineSource):
        live = True

        def __init__(self):
            super().__init__("replay")
            self._rs = rs
            config = rs.config()
            config.enable_device_from_file(str(db3), repeat_playback=False)
            self._start(config, queue=4)
            self._playback = self._profile.get_device().as_playback()

        def __iter__(self):
            stopped = rs.playback_status.stopped
            return self._frames(lambda: self._playback.current_status() == stopped)

    rec = Recording(rig_runs / "test" / "left")
    taken = []
    with Replay() as source:
        assert source._queue is not None
        for frame in source:
            taken.append((frame, time.monotonic()))
    # real-time playback may lose its very first frameset while the pipeline starts
    assert len(taken) >= len(rec) - 1
    stamps = [f.timestamp for f, _ in taken]
    assert np.all(np.diff(stamps) > 0)
    for frame, at in taken:
        i = int(np.argmin(np.abs(rec.timestamps - frame.timestamp)))
        assert abs(rec.timestamps[i] - frame.timestamp) < 1e-6
        np.testing.assert_array_equal(frame.depth, rec.frame(i).depth)
        assert frame.arrived is None or frame.arrived <= at


def test_tracking_a_db3_gives_the_rows_of_its_folder(rig_runs, left_model, db3, tmp_path):
    calib, model = left_model
    for name, source in (("folder", rig_runs / "test" / "left"), ("db3", db3)):
        _, out, _ = run_cli("track", source, "--calib", calib, "--model", model, "--smooth", "none",
                            "-o", tmp_path / f"{name}.csv", "--json-lines")
    folder = (tmp_path / "folder.csv").read_text().splitlines()
    played = (tmp_path / "db3.csv").read_text().splitlines()
    assert len(played) == len(folder) == 13
    # same frames, same estimates (the angle, position, status and residual columns)
    assert [r.split(",")[2:] for r in played] == [r.split(",")[2:] for r in folder]
    rows = [json.loads(line) for line in out.splitlines()]
    assert len(rows) == 12 and rows[0]["status"] in ("ok", "no_arm")
    truth, _ = Recording(rig_runs / "test" / "left").state_at()
    ok = [r for r in rows if r["status"] == "ok"]
    errors = [abs(r["alpha0_deg"] - truth[r["frame"], 0]) for r in ok]
    assert len(ok) >= 10 and np.median(errors) < 5.0


def test_a_truncated_db3_keeps_the_rows_before_the_cut(left_model, db3, tmp_path):
    calib, model = left_model
    cut = tmp_path / "cut.db3"
    data = db3.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    code, _, err = run_cli("track", cut, "--calib", calib, "--model", model, "-o",
                           tmp_path / "cut.csv", check=False)
    if code == 0:  # the SDK read part of it: the rows read are there, the end is reported
        rows = (tmp_path / "cut.csv").read_text().splitlines()
        assert 1 <= len(rows) <= 13
    else:  # or the SDK refused the file at once: one line saying so
        assert err.strip().startswith("o3dtrack: error:") and len(err.strip().splitlines()) == 1


def test_bad_sources_give_one_line(tmp_path, left_model):
    calib, model = left_model
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"not a bag")
    for source, message in ((junk, "junk.bag: not a readable RealSense recording or ROS bag"),
                            (tmp_path / "missing", "not found"),
                            ("realsense:12345", "RealSense camera")):
        code, _, err = run_cli("track", source, "--calib", calib, "--model", model, "-o",
                               tmp_path / "o.csv", check=False)
        assert code == 1 and message in err and len(err.strip().splitlines()) == 1, err
    with pytest.raises(SourceError, match="unknown source"):
        (tmp_path / "x.txt").write_text("x")
        open_source(tmp_path / "x.txt")


def test_an_unreadable_frame_is_a_status_not_the_end(rig_runs, tmp_path):
    import shutil

    copy = tmp_path / "rec"
    shutil.copytree(rig_runs / "test" / "left", copy)
    (copy / "depth" / "00003.png").write_bytes(b"broken")
    items = list(FolderSource(copy))
    assert len(items) == 12
    assert isinstance(items[3], BadFrame) and "unreadable" in items[3].reason
    assert not any(isinstance(i, BadFrame) for i in items[:3] + items[4:])
