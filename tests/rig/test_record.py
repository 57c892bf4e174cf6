"""`o3dtrack record` on the virtual rig (the simulated uArm on a pseudo-terminal, simulated
cameras drawing where its links truly are), end to end, and the faults of real hardware."""

import errno

import numpy as np
import pytest

from o3dtrack.io.recording import Frame, Recording, RecordingWriter
from o3dtrack.rig.record import CameraStats, LiveCamera, record_run
from o3dtrack.sim.virtual_arm import VirtualArm
from o3dtrack.vision.calibration import Calibration, pose_error, workspace_error

from conftest import run_cli

pytest.importorskip("serial")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Holds, a short grid and a short squares run recorded from the virtual rig's left camera."""
    out = tmp_path_factory.mktemp("record")
    for split, args in (("hold", ["--trajectory", "hold", "--hold-seconds", "1.5"]),
                        ("train", ["--trajectory", "grid", "--duration", "45"]),
                        ("test", ["--trajectory", "squares", "--duration", "15"])):
        _, out_text, _ = run_cli("record", "-o", out / split, "--camera", "sim:left", "--robot",
                                 "virtual", *args)
        assert "0 dropped" in out_text
    return out, out_text


def _log_error(text):
    """The median, 99th percentile and worst (degrees) of record's line on the log against the
    virtual arm's true state."""
    line = text.split("true state: ")[1].split("\n")[0]
    return tuple(float(part.split()[0]) for part in line.split(", "))


@pytest.mark.slow
@pytest.mark.xdist_group("recorded")
def test_the_virtual_rig_records_a_run_on_one_clock(recorded):
    out, text = recorded
    rec = Recording(out / "train" / "left")
    # 6 FPS for 45 s, and the log at 25 Hz over the same span, on the same clock
    assert abs(len(rec) - 6 * 45) <= 3
    states = np.loadtxt(out / "train" / "left" / "robot_state.csv", delimiter=",", skiprows=1)
    assert states[0, 0] < rec.timestamps[1] and states[-1, 0] > rec.timestamps[-2]
    assert np.median(np.diff(states[:, 0])) == pytest.approx(1 / 25, abs=0.005)
    # the log interpolated to the frames against where the links were: one sample the host
    # delayed (a slow VM's scheduling) makes the worst, while a clock off by a frame would put
    # the median and the 99th percentile degrees off
    median, p99, worst = _log_error(text)
    assert median < 0.2 and p99 < 0.3 and worst < 1.0
    # the grid moved every joint
    assert np.all(np.ptp(states[:, 1:], axis=0) > 15.0)


@pytest.mark.slow
@pytest.mark.xdist_group("recorded")
def test_calibrate_train_track_evaluate_on_a_recorded_run(recorded, arm, tmp_path):
    out, _ = recorded
    calib = tmp_path / "left.json"
    run_cli("calibrate", out / "hold" / "left", "--background", out / "train" / "left",
            "--refine", out / "train" / "left", "-o", calib)
    truth = Recording(out / "hold" / "left").cam2robot
    estimate = Calibration.load(calib).cam2robot
    assert pose_error(estimate, truth)[0] < 1.0
    assert workspace_error(estimate, truth, arm) < 0.005
    run_cli("train", "graph", "--train", out / "train" / "left", "--calib", calib,
            "-o", tmp_path / "graph", "--shape", "tubes")  # our own arm: its tubes will do
    run_cli("track", out / "test" / "left", "--calib", calib, "--model", tmp_path / "graph",
            "-o", tmp_path / "t.csv")
    _, text, _ = run_cli("evaluate", tmp_path / "t.csv", "--truth", out / "test" / "left")
    # a 45 s grid is a tenth of a training run: the fit holds to a few degrees
    assert float(text.split("err_alpha")[1].split()[0]) < 4.0


def _rows(folder):
    return sum(1 for _ in open(folder / "frames.csv")) - 1


def test_a_robot_that_stops_answering_ends_the_run_and_keeps_the_frames(arm, tmp_path):
    virtual = VirtualArm(arm, start_deg=np.degrees(arm.reference_poses[0]), silent_after_s=2.0)
    report = record_run(tmp_path, ["sim:left"], virtual, arm, "hold", hold_s=1.0)
    assert report.ended is not None and "no reply" in report.ended
    frames = report.cameras["left"].frames
    assert frames >= 6 and _rows(tmp_path / "left") == frames
    assert len(Recording(tmp_path / "left")) == frames


def test_a_port_that_answers_garbage_is_named(arm, tmp_path):
    virtual = VirtualArm(arm, garbage=True)
    report = record_run(tmp_path, ["sim:left"], virtual, arm, "hold", hold_s=1.0)
    assert "not the uArm's protocol" in report.ended


def test_no_robot_and_a_target_out_of_reach_are_one_line(tmp_path):
    code, _, err = run_cli("record", "-o", tmp_path / "a", "--camera", "sim:left", "--robot",
                           "/dev/no-such-port", check=False)
    assert code == 1 and len(err.strip().splitlines()) == 1 and "serial port" in err
    code, _, err = run_cli("record", "-o", tmp_path / "b", "--camera", "sim:left", "--robot", "virtual",
                           "--trajectory", "hold", "--pose", "90,150,30", check=False)
    assert code == 1 and "alpha1 = 150.00 deg is outside its range" in err
    assert not (tmp_path / "b").exists()  # refused before anything was written
    code, _, err = run_cli("record", "-o", tmp_path / "c", "--camera", "sim:left", "--camera",
                           "sim:left", "--robot", "virtual", check=False)
    assert code == 1 and "--name" in err and not (tmp_path / "c").exists()
    code, _, err = run_cli("record", "-o", tmp_path / "d", "--camera", "sim:left", "--name", "a",
                           "--name", "b", "--robot", "virtual", check=False)
    assert code == 2 and "one --name per --camera" in err


def test_a_full_disk_ends_the_run_and_keeps_what_was_written(arm, tmp_path, monkeypatch):
    real = RecordingWriter.write_frame

    def write_frame(self, *args, **kwargs):
        if self.count >= 5:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(RecordingWriter, "write_frame", write_frame)
    virtual = VirtualArm(arm, start_deg=np.degrees(arm.reference_poses[0]))
    report = record_run(tmp_path, ["sim:left"], virtual, arm, "hold", hold_s=2.0)
    assert "No space left on device" in report.ended
    assert _rows(tmp_path / "left") == 5 == report.cameras["left"].frames
    assert len(Recording(tmp_path / "left")) == 5


def test_a_signal_inside_compiled_code_still_halts_the_arm(arm, tmp_path, monkeypatch):
    """Ctrl-C that lands in compiled code reaches Python as that code's SystemError: the run
    must still take it for Ctrl-C (the arm halted, the recording kept), not for a crash."""
    from o3dtrack.rig.record import Recorder

    real, halted = Recorder.dwell, []

    def dwell(self, seconds):
        real(self, seconds)
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise SystemError("<built-in function render> returned a result with an exception "
                              "set") from exc

    monkeypatch.setattr(Recorder, "dwell", dwell)
    monkeypatch.setattr(Recorder, "halt", lambda self: halted.append(self.state_deg()))
    virtual = VirtualArm(arm, start_deg=np.degrees(arm.reference_poses[0]))
    report = record_run(tmp_path, ["sim:left"], virtual, arm, "hold", hold_s=1.0)
    assert report.ended == "interrupted" and len(halted) == 1
    np.testing.assert_allclose(halted[0], np.degrees(arm.reference_poses[0]), atol=1.0)
    frames = report.cameras["left"].frames
    assert frames >= 3 and _rows(tmp_path / "left") == frames == len(Recording(tmp_path / "left"))


def test_a_start_cut_short_stops_what_it_started_and_closes_the_files(arm, tmp_path,
                                                                      monkeypatch):
    """A signal or an error while the second camera's thread starts: the robot log and the
    first camera stop, and the recordings already opened are closed whole."""
    import threading
    import time

    real = threading.Thread.start

    def start(self):
        real(self)
        if self.name == "camera-b":
            time.sleep(0.5)  # the robot log and camera a have written by now
            raise KeyboardInterrupt

    monkeypatch.setattr(threading.Thread, "start", start)
    virtual = VirtualArm(arm, start_deg=np.degrees(arm.reference_poses[0]))
    with pytest.raises(KeyboardInterrupt):
        record_run(tmp_path, ["sim:left", "sim:right"], virtual, arm, "hold", hold_s=1.0,
                   names=["a", "b"])
    running = [t.name for t in threading.enumerate()
               if t.name.startswith("camera-") or t.name == "robot-state"]
    assert running == []
    frames = _rows(tmp_path / "a")
    assert frames >= 1 and len(Recording(tmp_path / "a")) == frames


class _Unplugged:
    """A RealSense source whose camera goes away after a few frames, as the SDK reports it."""

    name = "realsense:123"

    def __init__(self, frames):
        self.frames, self.ended = frames, None

    def __iter__(self):
        for i in range(self.frames):
            yield Frame(i, i / 30.0 if i < 3 else (i + 2) / 30.0, np.zeros((4, 6, 3), np.uint8),
                        np.full((4, 6), 500, np.uint16), np.eye(3), 1000.0)
        self.ended = "realsense:123: no frame for 2 s"


def test_a_camera_unplugged_mid_run_ends_its_stream_with_the_reason():
    import threading

    camera = LiveCamera(_Unplugged(6), fps=30)
    camera.first_frame()
    assert (camera.width, camera.height) == (6, 4)
    stats = CameraStats()
    got = list(camera.frames(threading.Event(), lambda: 1.0, 0.0, stats))
    assert len(got) == 6 and stats.ended == "realsense:123: no frame for 2 s"
    assert stats.dropped == 2  # the device's clock skipped two frames between 2 and 3


@pytest.mark.slow
@pytest.mark.xdist_group("recorded")
def test_a_db3_plays_as_a_live_camera_through_the_realsense_sdk(recorded, arm, tmp_path):
    """The RealSense SDK's code path: a .db3 played back by pyrealsense2 as a camera, in real
    time, while the (virtual) robot is logged; the file's end ends the run, keeping it all."""
    pytest.importorskip("pyrealsense2")
    from o3dtrack.io.sources import write_db3

    out, _ = recorded
    source = Recording(out / "test" / "left")
    write_db3(tmp_path / "cam.db3", source, fps=6)
    report = record_run(tmp_path / "rec", [tmp_path / "cam.db3"], "virtual", arm, "free",
                        duration=60.0)
    assert report.ended is not None  # the file ended before the 60 s
    played = Recording(tmp_path / "rec" / "cam")
    assert len(played) == report.cameras["cam"].frames >= len(source) - 1
    # paced by the file's own clock: the frames' host times keep the recording's spacing
    np.testing.assert_allclose(np.diff(played.timestamps), np.diff(source.timestamps)[:len(played) - 1],
                               atol=0.05)
    np.testing.assert_allclose(played.K, source.K, atol=1e-3)
    np.testing.assert_array_equal(played.frame(3).depth, source.frame(3).depth)


@pytest.mark.parametrize("sig, code, said", [("SIGINT", 130, "interrupted"),
                                              ("SIGTERM", 143, "terminated")],
                         ids=["Ctrl-C", "SIGTERM"])
def test_ctrl_c_stops_the_arm_then_the_recording_and_keeps_it(tmp_path, sig, code, said):
    import signal
    import subprocess
    import sys
    import time

    process = subprocess.Popen(
        [sys.executable, "-c", "from o3dtrack.cli import main; main()", "record", "-o", str(tmp_path),
         "--camera", "sim:left", "--robot", "virtual", "--trajectory", "grid"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    folder = tmp_path / "left"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not (folder / "frames.csv").exists()
                                           or _rows(folder) < 12):
        time.sleep(0.2)
    process.send_signal(getattr(signal, sig))
    out, err = process.communicate(timeout=30)
    assert process.returncode == code, err
    assert f"{said}; what was recorded is kept" in err and "Traceback" not in err
    frames = int(out.split("left: ")[1].split()[0])
    assert frames >= 12 and _rows(folder) == frames == len(Recording(folder))
    states = np.loadtxt(folder / "robot_state.csv", delimiter=",", skiprows=1)
    assert len(states) > 2 * frames  # 25 Hz against 6 FPS


@pytest.mark.parametrize("sig, code, said", [("SIGINT", 130, "o3dtrack: interrupted"),
                                              ("SIGTERM", 143, "o3dtrack: terminated (SIGTERM)")],
                         ids=["Ctrl-C", "SIGTERM"])
def test_a_signal_as_record_starts_is_one_line(tmp_path, sig, code, said):
    """While the commands load, before a camera or the robot is open: the status and one
    line, no traceback, and no recording folder left half made."""
    import signal
    import subprocess
    import sys
    import time

    process = subprocess.Popen(
        [sys.executable, "-m", "o3dtrack", "record", "-o", str(tmp_path / "rec"), "--camera",
         "sim:left", "--robot", "virtual", "--trajectory", "grid"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(0.3)
    process.send_signal(getattr(signal, sig))
    _, err = process.communicate(timeout=30)
    assert process.returncode == code and "Traceback" not in err, err
    assert err.strip().splitlines()[-1] == said
    assert not (tmp_path / "rec" / "left" / "frames.csv").exists()


@pytest.mark.slow
def test_two_cameras_record_into_their_named_folders_on_one_clock(tmp_path):
    run_cli("record", "-o", tmp_path, "--camera", "sim:left", "--camera", "sim:right", "--name", "a",
            "--name", "b", "--robot", "virtual", "--trajectory", "hold", "--hold-seconds", "0.5")
    a, b = Recording(tmp_path / "a"), Recording(tmp_path / "b")
    assert abs(len(a) - len(b)) <= 2 and min(len(a), len(b)) >= 6
    # the same ticks: a frame one camera drops on a loaded machine leaves the rest on them
    gaps = np.abs(a.timestamps[:, None] - b.timestamps[None, :]).min(axis=1)
    assert (gaps < 1e-9).sum() >= min(len(a), len(b)) - 2
    assert (tmp_path / "a" / "robot_state.csv").read_text() == \
        (tmp_path / "b" / "robot_state.csv").read_text()
    assert not np.allclose(a.cam2robot, b.cam2robot)
