"""The bad-input table: what a user may feed the tool, and what they see.

Each row corrupts a copy of a short simulated run, its calibration or its model, runs a command,
and expects either one line naming the file and the problem (exit 1) or a per-frame status with
the run going on. The README's "Bad input" table is this one.
"""

from __future__ import annotations

import csv
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import run_cli


@dataclass
class Inputs:
    """A copy of the test run (``rec``), its calibration (``calib``, background beside it) and a
    graph model (``model``), free to corrupt; ``out`` is where the command writes."""

    rec: Path
    calib: Path
    model: Path
    out: Path
    args: tuple = ()

    def depth_files(self):
        return sorted((self.rec / "depth").glob("*.png"))

    def edit_lines(self, name, edit):
        path = self.rec / name
        lines = path.read_text().splitlines()
        path.write_text("\n".join(edit(lines)) + "\n")

    def edit_json(self, path, edit):
        data = json.loads(path.read_text())
        edit(data)
        path.write_text(json.dumps(data))


@pytest.fixture
def inputs(rig_runs, left_model, tmp_path):
    calib, model = left_model
    shutil.copytree(rig_runs / "test" / "left", tmp_path / "rec")
    shutil.copy(calib, tmp_path / calib.name)
    background = json.loads(calib.read_text())["background"]
    shutil.copy(calib.parent / background, tmp_path / background)
    shutil.copytree(model, tmp_path / "model")
    return Inputs(tmp_path / "rec", tmp_path / calib.name, tmp_path / "model",
                  tmp_path / "out.csv")


def track(inputs, *extra):
    return run_cli("track", inputs.rec, "--calib", inputs.calib, "--model", inputs.model,
                   "-o", inputs.out, *inputs.args, *extra, check=False)


def statuses(path):
    with open(path, newline="") as f:
        return [row["status"] for row in csv.DictReader(f)]


# ---------------------------------------------------------------- the corruptions
def depth_all_zero(i):
    for p in i.depth_files():
        cv2.imwrite(str(p), np.zeros((480, 640), np.uint16))


def depth_wrong_size(i):
    for p in i.depth_files()[3:5]:
        cv2.imwrite(str(p), np.zeros((240, 320), np.uint16))


def depth_8_bit(i):
    for p in i.depth_files():
        cv2.imwrite(str(p), (cv2.imread(str(p), cv2.IMREAD_UNCHANGED) // 256).astype(np.uint8))


def depth_in_metres(i):
    # a recording in metres stored as uint16: every depth 0, 1 or 2
    for p in i.depth_files():
        depth = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(p), np.round(depth / 1000).astype(np.uint16))


def depth_scale_1(i):
    # millimetres, but intrinsic.json says one unit per metre
    i.edit_json(i.rec / "intrinsic.json", lambda d: d.update(depth_scale=1.0))


def colour_missing(i):
    shutil.rmtree(i.rec / "color")


def depth_file_missing(i):
    i.depth_files()[5].unlink()


def no_frames(i):
    for folder in ("color", "depth", "masks"):
        for p in (i.rec / folder).iterdir():
            p.unlink()
    (i.rec / "frames.csv").unlink()


def frames_unsorted(i):
    i.edit_lines("frames.csv", lambda l: l[:4] + [l[5], l[4]] + l[6:])


def frames_duplicate_time(i):
    def edit(lines):
        frame, _ = lines[5].split(",")
        lines[5] = f"{frame},{lines[4].split(',')[1]}"
        return lines
    i.edit_lines("frames.csv", edit)


def frames_text(i):
    i.edit_lines("frames.csv", lambda l: l[:4] + ["3,abc"] + l[5:])


def intrinsic_fx_zero(i):
    i.edit_json(i.rec / "intrinsic.json", lambda d: d["intrinsic_matrix"].__setitem__(0, 0.0))


def _cam2robot(i, edit):
    def change(data):
        T = np.array(data["cam2robot"])
        edit(T)
        data["cam2robot"] = T.tolist()
    i.edit_json(i.calib, change)


def calib_not_a_rotation(i):
    _cam2robot(i, lambda T: T.__setitem__((0, 0), T[0, 0] * 1.3))


def calib_nan(i):
    _cam2robot(i, lambda T: T.__setitem__((1, 3), np.nan))


def calib_other_camera(i):
    # calibrated with another camera, whose focal length differs by 5%
    i.edit_json(i.calib, lambda d: d["intrinsic"]["intrinsic_matrix"].__setitem__(
        0, d["intrinsic"]["intrinsic_matrix"][0] * 1.05))


def manifest_missing_key(i):
    i.edit_json(i.model / "manifest.json", lambda d: d.pop("config"))


def npz_truncated(i):
    path = i.model / "correction.npz"
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def npz_tampered(i):
    path = i.model / "shape.npz"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def kind_of_another(i):
    i.edit_json(i.model / "manifest.json", lambda d: d.update(kind="cnn"))


def newer_format(i):
    i.edit_json(i.model / "manifest.json", lambda d: d.update(format=99, o3dtrack_version="99.1.0"))


def _arm(i, edit):
    from o3dtrack.arm.loader import default_arm_path

    text = edit(default_arm_path().read_text())
    (i.rec.parent / "arm.toml").write_text(text)
    i.args = ("--arm", i.rec.parent / "arm.toml")


def arm_missing_key(i):
    _arm(i, lambda t: "\n".join(line for line in t.splitlines()
                                if not line.startswith("forearm =")))


def arm_negative_length(i):
    _arm(i, lambda t: t.replace("lower_arm = 142.07", "lower_arm = -142.07"))


def output_under_a_file(i):
    # a missing folder above the output is made; a file where a folder should be is refused
    (i.out.parent / "taken").write_text("")
    i.out = i.out.parent / "taken" / "out.csv"


def output_read_only(i):
    if os.geteuid() == 0:
        # root writes anywhere it may chmod; sysfs refuses new files to everyone
        i.out = Path("/sys/o3dtrack-out.csv")
    else:
        folder = i.out.parent / "read-only"
        folder.mkdir()
        folder.chmod(0o500)
        i.out = folder / "out.csv"


# (row, corruption, message) for rows that end in one line and exit 1
REFUSED = [
    ("depth in metres as uint16", depth_in_metres, r"rec: frame 0's median depth is 0\.001 m .*"
                                                   r"depth_scale looks 1000 times too large"),
    ("depth_scale 1 for millimetres", depth_scale_1, r"rec: frame 0's median depth is \d+ m .*"
                                                     r"depth_scale looks 1000 times too small"),
    ("colour folder missing", colour_missing, r"rec/color: folder missing"),
    ("no frame at all", no_frames, r"rec: no frame in it; .*out\.csv holds only its header"),
    ("frames.csv unsorted", frames_unsorted, r"frames\.csv: frame column must count 0, 1, 2"),
    ("frames.csv duplicated time", frames_duplicate_time,
     r"frames\.csv: timestamps not increasing at row 4"),
    ("frames.csv text in a number", frames_text, r"frames\.csv: line 5 is malformed: 3,abc"),
    ("intrinsic.json fx = 0", intrinsic_fx_zero,
     r"intrinsic\.json: focal lengths fx=0, fy=\d+ \(they must be positive pixels\)"),
    ("calibration not a rotation", calib_not_a_rotation,
     r"left\.json: invalid calibration file \(Expected a rotation"),
    ("calibration NaN", calib_nan, r"left\.json: invalid calibration file \(Expected finite"),
    ("calibration of another camera", calib_other_camera,
     r"left\.json: calibrated for another camera or mode \(640x480, fx=403\.2.*frame 0 is "
     r"640x480, fx=384\.0"),
    ("manifest missing a key", manifest_missing_key,
     r"model/manifest\.json: malformed graph configuration \('config'\)"),
    ("npz cut short", npz_truncated, r"model/correction\.npz: cannot read correction model"),
    ("npz tampered", npz_tampered, r"model/shape\.npz: unreadable shape file"),
    ("manifest of another kind", kind_of_another,
     r"model: no weights\.safetensors; it holds a graph model's correction\.npz"),
    ("model of a newer format", newer_format,
     r"model: model format 99 \(made by o3dtrack 99\.1\.0\), newer than the formats up to 1 "
     r"this o3dtrack .* reads; upgrade"),
    ("arm TOML missing a key", arm_missing_key, r"arm\.toml: missing or malformed entry 'forearm'"),
    ("arm TOML negative length", arm_negative_length,
     r"arm\.toml: dimensions_mm\.lower_arm = -142\.07 \(a link's length must be positive\)"),
    ("output under a file", output_under_a_file, r"out\.csv: .*taken is a file, not a folder"),
    ("output folder read-only", output_read_only, r"out\.csv: cannot create it \("),
]


@pytest.mark.parametrize("corrupt, message", [r[1:] for r in REFUSED],
                         ids=[r[0] for r in REFUSED])
def test_refused_in_one_line(inputs, corrupt, message):
    import re

    corrupt(inputs)
    code, _, err = track(inputs)
    lines = [line for line in err.splitlines() if line.startswith("o3dtrack:")]
    assert code == 1, err
    assert len(lines) == 1 and lines[0].startswith("o3dtrack: error: "), err
    assert re.search(message, lines[0]), lines[0]


# (row, corruption, frames with a status, that status, what stderr says of them)
PER_FRAME = [
    ("depth all zero", depth_all_zero, range(12), "no_depth", ()),
    ("depth of the wrong size", depth_wrong_size, [3, 4], "bad_frame",
     ("frame 4: ", "depth/00004.png: image is 320x240, expected 640x480 (intrinsic.json)")),
    ("depth 8-bit", depth_8_bit, range(12), "bad_frame",
     ("depth/00011.png: expected a single-channel uint16 image, got uint8",)),
    ("a depth file missing mid-run", depth_file_missing, [5], "bad_frame",
     ("frame 5: ", "depth/00005.png: missing")),
]


@pytest.mark.parametrize("corrupt, frames, status, said", [r[1:] for r in PER_FRAME],
                         ids=[r[0] for r in PER_FRAME])
def test_a_status_per_frame_and_the_run_goes_on(inputs, corrupt, frames, status, said):
    corrupt(inputs)
    code, _, err = track(inputs, "--smooth", "none")
    assert code == 0, err
    rows = statuses(inputs.out)
    assert len(rows) == 12
    assert [k for k, s in enumerate(rows) if s == status] == list(frames)
    assert sum(s == "ok" for s in rows) >= 0.8 * (12 - len(frames))
    for text in said:
        assert text in err


def untrained_cnn(arm, path):
    """A CNN model directory with an untrained small network (what loading and running cost,
    without minutes of training)."""
    pytest.importorskip("torch")
    from o3dtrack.estimators.cnn.network import ArmNet, CloudCoder
    from o3dtrack.tracking.models import CnnModel

    model = CnnModel(arm)
    model.coder_ = CloudCoder.for_arm(arm)
    model.net_ = ArmNet(model.coder_.grid.size, (8, 8, 8, 8))
    model.smoother_, model.training_ = None, {}
    return model.save(path)


def test_cnn_weights_cut_short(inputs, arm, tmp_path):
    """An untrained network's directory with its weights cut in half: one line naming them."""
    untrained_cnn(arm, tmp_path / "cnn")
    weights = tmp_path / "cnn" / "weights.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    inputs.model = tmp_path / "cnn"
    code, _, err = track(inputs, "--smooth", "none")
    lines = [line for line in err.splitlines() if line.startswith("o3dtrack:")]
    assert code == 1 and len(lines) == 1, err
    assert "cnn/weights.safetensors: unreadable, damaged or cut short" in lines[0]


def test_robot_log_gap_limits_and_header_only_where_the_log_is_used(inputs, arm):
    """Tracking needs no robot log; where it is used (evaluate, train) a gap of 2 s is not
    interpolated across, states outside the joint limits are not the arm's, and a log with a
    header only is one line."""
    from o3dtrack.io.recording import Recording

    code, _, err = track(inputs)
    assert code == 0, err
    stamps = Recording(inputs.rec).timestamps
    log = inputs.rec / "robot_state.csv"
    rows = log.read_text().splitlines()

    def at(t):
        return float(t.split(",")[0])

    gap = [r for r in rows[1:] if abs(at(r) - stamps[5]) < 1.0]
    limits = [r for r in rows[1:] if abs(at(r) - stamps[8]) < 0.3]
    kept = [rows[0]] + [r for r in rows[1:] if r not in gap]
    kept = [",".join([r.split(",")[0], r.split(",")[1], "250.0", r.split(",")[3]])
            if r in limits else r for r in kept]
    log.write_text("\n".join(kept) + "\n")
    _, out, err = run_cli("evaluate", inputs.out, "--truth", inputs.rec)
    assert "robot_state.csv: 1 frames fall in gaps of the log; not scored" in err
    assert "robot_state.csv: 1 frames' states lie outside the arm's joint limits" in err
    truth, inside = Recording(inputs.rec).state_at()
    assert not inside[5] and inside[4] and inside[6] and np.isnan(truth[5]).all()

    log.write_text(rows[0] + "\n")
    code, _, err = track(inputs, "--smooth", "none")
    assert code == 0 and len(statuses(inputs.out)) == 12
    code, _, err = run_cli("evaluate", inputs.out, "--truth", inputs.rec, check=False)
    assert code == 1 and "robot_state.csv: needs at least two rows to interpolate" in err
    assert len(err.strip().splitlines()) == 1


def test_a_full_disk_mid_run_keeps_the_rows_written(inputs, monkeypatch):
    """The disk fills after 5 rows: one line says so, and the file holds those 5 whole rows
    (a row cut by the full disk is taken back)."""
    import builtins

    from o3dtrack.io import output

    class FillingFile:
        def __init__(self, file):
            self.file, self.lines = file, 0

        def write(self, text):
            self.lines += 1
            if self.lines > 6:  # the header, then 5 rows
                self.file.write(text[: len(text) // 2])
                self.file.flush()
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return self.file.write(text)

        def __getattr__(self, name):
            return getattr(self.file, name)

    monkeypatch.setattr(output, "open", lambda *a, **k: FillingFile(builtins.open(*a, **k)),
                        raising=False)
    code, _, err = track(inputs, "--smooth", "none")
    monkeypatch.undo()
    assert code == 1
    assert "out.csv: cannot write (No space left on device); the 5 rows before it are kept" in err
    from o3dtrack.io.output import read_track

    frame, _, angles, _, ok = read_track(inputs.out)
    assert list(frame) == [0, 1, 2, 3, 4] and np.isfinite(angles[ok]).all()
    assert inputs.out.read_text().endswith("\n")


def test_db3_cut_at_random_offsets(rig_runs, left_model, tmp_path):
    """A .db3 cut anywhere: refused in one line where what is left cannot be opened, else the
    rows before the cut, and a line that says the file ends early."""
    pytest.importorskip("pyrealsense2")
    from o3dtrack.io.recording import Recording
    from o3dtrack.io.sources import write_db3

    calib, model = left_model
    whole = tmp_path / "whole.db3"
    write_db3(whole, list(Recording(rig_runs / "test" / "left")), fps=30)
    data = whole.read_bytes()
    rng = np.random.default_rng(3)
    outcomes = set()
    for k, cut in enumerate(sorted(rng.integers(1, len(data), 10))):
        path = tmp_path / f"cut{k}.db3"
        path.write_bytes(data[:cut])
        out = tmp_path / f"cut{k}.csv"
        code, _, err = run_cli("track", path, "--calib", calib, "--model", model, "-o", out,
                               check=False)
        if code == 1:
            lines = [line for line in err.splitlines() if line.startswith("o3dtrack: error")]
            assert len(lines) == 1 and str(path) in lines[0], err
            outcomes.add("refused")
        else:
            assert code == 0, err
            rows = statuses(out)
            assert 1 <= len(rows) <= 12
            outcomes.add("rows")
    assert outcomes  # every cut ended in one of the two


def _resized(frame, depth_size, colour_size):
    """The frame as a camera of another mode at the same viewpoint would give it: depth
    resampled to ``depth_size`` (intrinsics scaled), colour to ``colour_size``."""
    from o3dtrack.io.recording import Frame

    (wd, hd), (wc, hc) = depth_size, colour_size
    h, w = frame.depth.shape
    K = frame.K * np.array([[wd / w], [hd / h], [1.0]])
    return Frame(frame.index, frame.timestamp, cv2.resize(frame.color, (wc, hc)),
                 cv2.resize(frame.depth, (wd, hd), interpolation=cv2.INTER_NEAREST), K,
                 frame.depth_scale)


def _recorded(rig_runs, path, depth_size=(640, 480), colour_size=(640, 480), **options):
    pytest.importorskip("pyrealsense2")
    from o3dtrack.io.recording import Recording
    from o3dtrack.io.sources import write_db3

    frames = [_resized(f, depth_size, colour_size) for f in Recording(rig_runs / "test" / "left")]
    write_db3(path, frames, fps=30, **options)
    return path


def test_a_recording_without_depth_is_one_line(rig_runs, left_model, tmp_path):
    """A RealSense file that holds colour and no depth (real sample bags do): refused, naming
    what it holds, before an empty CSV is written."""
    calib, model = left_model
    path = _recorded(rig_runs, tmp_path / "colour.db3", streams=("color",))
    code, _, err = run_cli("track", path, "--calib", calib, "--model", model, "-o",
                           tmp_path / "out.csv", check=False)
    assert code == 1 and err.strip().splitlines() == [
        f"o3dtrack: error: {path}: holds no Z16 depth stream (color 640x480 rgb8); o3dtrack "
        "tracks from depth"]
    assert not (tmp_path / "out.csv").exists()


def test_a_1280x720_recording_is_read_at_its_depth_size(rig_runs, left_model, tmp_path):
    """What real D435 files hold: 1280x720 depth beside 1920x1080 colour. Its frames come at
    the depth's size with colour aligned to it, and a calibration made at 640x480 is refused
    in one line naming both modes."""
    from o3dtrack.io.sources import open_source

    calib, model = left_model
    path = _recorded(rig_runs, tmp_path / "hd.db3", (1280, 720), (1920, 1080))
    with open_source(path) as source:
        frames = list(source)
    assert len(frames) == 12 and all(f.depth.shape == (720, 1280) for f in frames)
    assert frames[0].color.shape == (720, 1280, 3)
    np.testing.assert_allclose(frames[0].K[0, 0], 2 * 384.0, rtol=1e-4)
    code, _, err = run_cli("track", path, "--calib", calib, "--model", model, "-o",
                           tmp_path / "out.csv", check=False)
    lines = [line for line in err.splitlines() if line.startswith("o3dtrack:")]
    assert code == 1 and len(lines) == 1, err
    assert "calibrated for another camera or mode (640x480" in lines[0]
    assert "frame 0 is 1280x720, fx=768.0" in lines[0]


@pytest.mark.slow
def test_colour_of_another_size_is_aligned_to_depth(rig_runs, left_model, tmp_path):
    """Colour recorded at twice the depth's size is reprojected onto the depth: where there is
    depth it is the colour of the same run recorded at the depth's size, and the tracker tracks
    it as well as that run, within the two runs' own frame-to-frame spread."""
    from o3dtrack.io.recording import Recording
    from o3dtrack.io.sources import open_source

    calib, model = left_model
    same = _recorded(rig_runs, tmp_path / "same.db3")
    other = _recorded(rig_runs, tmp_path / "other.db3", colour_size=(1280, 960))
    with open_source(same) as a, open_source(other) as b:
        pairs = list(zip(a, b))
    assert len(pairs) == 12
    for x, y in pairs:
        seen = x.depth > 0
        assert y.color.shape == x.color.shape
        # 1.3 of 255 here; colour 4 pixels off would be 2.4
        assert np.abs(y.color[seen].astype(int) - x.color[seen]).mean() < 2.0
    truth, _ = Recording(rig_runs / "test" / "left").state_at()
    errors = []
    for path in (same, other):
        out = path.with_suffix(".csv")
        run_cli("track", path, "--calib", calib, "--model", model, "-o", out, "--smooth", "none")
        with open(out, newline="") as f:
            rows = list(csv.DictReader(f))
        assert [r["status"] for r in rows] == ["ok"] * 12
        errors.append(np.array([[abs(float(r[f"alpha{j}_deg"]) - truth[int(r["frame"]), j])
                                 for j in range(3)] for r in rows]).ravel())
    # the reprojected colour is resampled, so the subtractor's mask differs by a few edge pixels
    # and this small test model's fits move by degrees; paired frame by frame and joint by joint,
    # the run is allowed three standard errors of those differences worse, no more
    worse = errors[1] - errors[0]
    assert worse.mean() < 3 * worse.std(ddof=1) / np.sqrt(len(worse)), (errors[0].mean(),
                                                                       errors[1].mean())


def test_a_bag_open3d_cannot_pair_says_so(tmp_path, monkeypatch):
    """Open3D's bag reader opens some real bags and yields nothing (colour that is not RGB8,
    streams at two frame rates): the source says so and names the reader that reads more."""
    o3d = pytest.importorskip("open3d")
    from types import SimpleNamespace

    from o3dtrack.io.sources import BagSource

    class Unpaired:
        metadata = SimpleNamespace(intrinsics=SimpleNamespace(intrinsic_matrix=np.eye(3)),
                                   depth_scale=1000.0, fps=30.0, stream_length_usec=2_000_000)

        def open(self, path):
            return True

        def is_eof(self):
            return True

        def close(self):
            pass

    monkeypatch.setattr(o3d.t.io, "RSBagReader", Unpaired)
    path = tmp_path / "sample.bag"
    path.write_bytes(b"#ROSBAG V2.0\n")
    source = BagSource(path)
    assert list(source) == []
    assert source.ended.startswith(f"{path}: Open3D's bag reader found no colour and depth "
                                   "frame pair in it")
    assert "pip install 'o3dtrack[camera]'" in source.ended


SIGNALS = [(signal.SIGINT, 130, "o3dtrack: interrupted"),
           (signal.SIGTERM, 143, "o3dtrack: terminated (SIGTERM)")]


def _rows_in(path):
    return len(path.read_text().splitlines()) - 1 if path.exists() else 0


def _signal_when(process, ready, sig, timeout=120):
    """Send ``sig`` to ``process`` once ``ready()`` holds (or it has ended); (status, stderr)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and process.poll() is None and not ready():
        time.sleep(0.01)
    if process.poll() is None:
        process.send_signal(sig)
    _, err = process.communicate(timeout=60)
    return process.returncode, err


# when the signal is sent: while Python starts and the commands load, while the model loads,
# mid-run, and as the last frame is written (then the offline smoothing rewrites the file)
TRACK_POINTS = {
    "starting": lambda started, out, frames: time.monotonic() - started > 0.3,
    "loading": lambda started, out, frames: time.monotonic() - started > 1.5,
    "tracking": lambda started, out, frames: _rows_in(out) > 3,
    "finishing": lambda started, out, frames: _rows_in(out) >= frames - 1,
}


# each point once, the two signals in turn (they take the same path once raised)
@pytest.mark.parametrize("point, sig, code, said",
                         [(point, *SIGNALS[k % 2]) for k, point in enumerate(TRACK_POINTS)],
                         ids=[f"{p}-{('Ctrl-C', 'SIGTERM')[k % 2]}"
                              for k, p in enumerate(TRACK_POINTS)])
def test_a_signal_at_any_point_of_track_keeps_every_row(rig_runs, left_model, tmp_path, sig,
                                                        code, said, point):
    """Ctrl-C or SIGTERM at any point of ``track``: its own exit status and one line, never a
    traceback, and the output either absent or whole rows, every frame from the first once (a
    signal that comes as the run ends may find it done: status 0 and the smoothed file)."""
    run = rig_runs / "train" / "left"
    frames = len(list((run / "depth").glob("*.png")))
    out = tmp_path / "out.csv"
    started = time.monotonic()
    process = _track_process(rig_runs, left_model, out)
    status, err = _signal_when(process, lambda: TRACK_POINTS[point](started, out, frames), sig)
    assert "Traceback" not in err, err
    assert status == code or (point == "finishing" and status == 0), err
    if status == code:
        assert [line for line in err.splitlines() if line.startswith("o3dtrack:")][-1] == said
    if point in ("starting", "loading"):
        assert _rows_in(out) == 0, "the signal came after the first row: move the point earlier"
    if out.exists():
        text = out.read_text()
        assert text.endswith("\n")
        rows = list(csv.DictReader(text.splitlines()))
        assert [int(r["frame"]) for r in rows] == list(range(len(rows)))
        assert len(rows) >= {"tracking": 3, "finishing": frames - 1}.get(point, 0)


@pytest.mark.slow
def test_soak_holds_its_memory(rig_runs, left_model, arm, tmp_path):
    """1000 frames of a looped run through the tracking loop with both kinds of model: every
    frame tracked and a line every 250, and the memory after warm-up grows by less than 50 MB
    (the run keeps its counts, not its rows)."""
    calib, model = left_model
    cnn = untrained_cnn(arm, tmp_path / "cnn")
    _, out, err = run_cli("bench", "soak", "--test", rig_runs / "test" / "left", "--calib", calib,
                          "--model", model, "--model", cnn, "--frames", 1000, "--every", 250)
    assert err.count("graph: graph: ") == 4 and err.count("cnn: cnn: ") == 4
    rows = {line.split(":")[0]: line.split()[2:] for line in out.splitlines()
            if line.startswith(("graph:", "cnn:"))}
    assert set(rows) == {"graph", "cnn"}
    for frames, _, end, growth, first, last, _ in rows.values():
        assert int(frames) == 1000 and float(end) > 0
        assert float(growth) < 50 and float(first) > 0 and float(last) > 0


def _track_process(rig_runs, left_model, out, *extra):
    calib, model = left_model
    return subprocess.Popen(
        [sys.executable, "-m", "o3dtrack", "track", str(rig_runs / "train" / "left"), "--calib",
         str(calib), "--model", str(model), "-o", str(out), *map(str, extra)],
        stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
@pytest.mark.parametrize("smooth", ["none", "offline"])
def test_resume_after_sigkill_loses_no_frame_and_repeats_none(rig_runs, left_model, arm,
                                                               tmp_path, smooth):
    """``track`` killed with SIGKILL at random frames (twice), then ``--resume``: the file ends
    with every frame of the recording once, in order; the rows written before each kill are
    kept as they were (unsmoothed runs) and the finished file is smoothed as a whole."""
    from o3dtrack.io.recording import Recording

    frames = len(Recording(rig_runs / "train" / "left"))
    out = tmp_path / "out.csv"
    rng = np.random.default_rng(7)
    before = []
    for attempt in range(2):
        kill_after = int(rng.integers(3, 30))
        process = _track_process(rig_runs, left_model, out, "--smooth", smooth, "--snapshots",
                                 tmp_path / "snap", "--every", 1, *(["--resume"] * attempt))
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and process.poll() is None:
            if out.exists() and out.read_text().count("\n") > len(before) + kill_after:
                break
            time.sleep(0.01)
        process.kill()
        process.communicate(timeout=60)
        text = out.read_text()
        whole = text[: text.rfind("\n") + 1].splitlines()
        assert whole[1: len(before) + 1] == before  # what was written stays
        before = whole[1:]
        assert 0 < len(before) < frames
    code, _, err = run_cli("track", rig_runs / "train" / "left", "--calib", left_model[0],
                           "--model", left_model[1], "-o", out, "--smooth", smooth, "--resume")
    rows = list(csv.DictReader(out.read_text().splitlines()))
    assert [int(r["frame"]) for r in rows] == list(range(frames))
    ok = [r for r in rows if r["status"] == "ok"]
    assert len(ok) >= 0.8 * frames
    if smooth == "none":
        assert out.read_text().splitlines()[1: len(before) + 1] == before
    # the resumed run tracks about as well as one that was never stopped (each resume starts
    # the fit cold, from its coarse search)
    from o3dtrack.report.metrics import evaluate_track

    whole = tmp_path / "whole.csv"
    run_cli("track", rig_runs / "train" / "left", "--calib", left_model[0], "--model",
            left_model[1], "-o", whole, "--smooth", smooth)
    resumed = evaluate_track(out, rig_runs / "train" / "left", arm)
    unbroken = evaluate_track(whole, rig_runs / "train" / "left", arm)
    assert resumed["misses"] <= unbroken["misses"] + 2
    assert resumed["err_alpha_deg"] < 1.2 * unbroken["err_alpha_deg"] + 0.3


def _fake_frameset(frame):
    """A frame as the RealSense SDK hands it over: depth and colour frames and a timestamp, ms."""
    from types import SimpleNamespace as NS

    depth = NS(get_data=lambda: frame.depth)
    color = NS(get_data=lambda: frame.color, get_profile=lambda: NS(format=lambda: "format.rgb8"))
    return NS(get_depth_frame=lambda: depth, get_color_frame=lambda: color,
              get_timestamp=lambda: frame.timestamp * 1000)


def _depth_only(frameset):
    """The frameset a syncer gives when depth (90 FPS) comes without colour (60 FPS)."""
    from types import SimpleNamespace as NS

    return NS(get_depth_frame=frameset.get_depth_frame, get_color_frame=lambda: None,
              get_timestamp=frameset.get_timestamp)


class _FakePipeline:
    """A RealSense pipeline's try_wait_for_frames over a script: frames, a stall (no frame for
    some seconds), the camera unplugged (no frame again, and gone from the device list)."""

    def __init__(self, script, camera):
        self.script, self.camera = list(script), camera

    def try_wait_for_frames(self, timeout_ms):
        while self.script:
            kind, value = self.script[0]
            if kind == "frame":
                self.script.pop(0)
                return True, _fake_frameset(value)
            if kind == "depth only":
                self.script.pop(0)
                return True, _depth_only(_fake_frameset(value))
            if kind == "stall" and value <= 0:
                self.script.pop(0)
                continue
            if kind == "stall":
                wait = min(value, timeout_ms / 1000)
                self.script[0] = ("stall", value - wait)
                time.sleep(wait)
                return False, None
            self.camera.plugged = False  # "unplug": from now on, nothing
            time.sleep(timeout_ms / 1000)
            return False, None
        time.sleep(timeout_ms / 1000)
        return False, None

    def stop(self):
        pass


def _fake_camera(script, first):
    """A live camera (the SDK's source code) over a pipeline that plays ``script``."""
    from o3dtrack.io.sources import _PipelineSource

    class FakeCamera(_PipelineSource):
        live = True
        silence_ms = 500

        def __init__(self):
            super().__init__("fake-camera")
            self._pipeline = _FakePipeline(script, self)
            self._align, self._has_color = None, True
            self._K, self._depth_scale = first.K, first.depth_scale
            self.plugged = True

        def _connected(self):
            return self.plugged

        def __iter__(self):
            return self._frames(lambda: False)

    return FakeCamera()


def test_depth_faster_than_colour_reuses_the_last_colour(rig_runs):
    """Depth at 90 FPS beside colour at 60: a frameset without colour carries the last colour
    frame (never black, which the background subtractor would take for the arm)."""
    from o3dtrack.io.recording import Recording

    frames = list(Recording(rig_runs / "test" / "left"))[:6]
    script = [("frame" if k % 3 != 1 else "depth only", f) for k, f in enumerate(frames)]
    got = list(_fake_camera(script + [("unplug", None)], frames[0]))
    assert [f.index for f in got] == list(range(6))
    for k, frame in enumerate(got):
        np.testing.assert_array_equal(frame.depth, frames[k].depth)
        np.testing.assert_array_equal(frame.color, frames[k - 1 if k % 3 == 1 else k].color)


def test_the_colour_mode_asked_of_a_camera():
    """The grey level is used at half the depth's size: a D435's smallest colour mode at least
    that large, at the depth's rate, else the fastest below it (its colour tops out at 60)."""
    from o3dtrack.io.sources import colour_mode

    d435 = [(w, h, r) for w, h, rates in [
        (320, 180, (6, 30, 60)), (320, 240, (6, 30, 60)), (424, 240, (6, 15, 30, 60)),
        (640, 360, (6, 15, 30, 60)), (640, 480, (6, 15, 30, 60)), (848, 480, (6, 15, 30, 60)),
        (960, 540, (6, 15, 30, 60)), (1280, 720, (6, 15, 30)), (1920, 1080, (6, 15, 30))]
        for r in rates]
    assert colour_mode((848, 480), 90, d435) == (424, 240, 60)
    assert colour_mode((640, 480), 30, d435) == (320, 240, 30)
    assert colour_mode((640, 480), 90, d435) == (320, 240, 60)
    assert colour_mode((640, 480), 15, d435) == (640, 480, 15)  # 320x240 has no 15 FPS
    assert colour_mode((1280, 720), 30, d435) == (640, 360, 30)
    assert colour_mode((640, 480), 30, [(1920, 1080, 30)]) == (1920, 1080, 30)
    assert colour_mode((640, 480), 30, []) is None


def test_a_live_camera_that_stalls_then_is_unplugged(rig_runs, left_model, arm, tmp_path):
    """A camera that gives 4 frames, stalls for 3 s, gives 4 more and is unplugged: the stall is
    rows marked no_frame (one for each half second of silence) and the run goes on; the unplug
    ends the run cleanly, every row in the file."""

    from o3dtrack.io.recording import Recording
    from o3dtrack.tracking.loop import track_source
    from o3dtrack.tracking.models import load_model
    from o3dtrack.tracking.trackers import make_tracker
    from o3dtrack.vision.camera import Camera

    frames = list(Recording(rig_runs / "test" / "left"))
    script = ([("frame", f) for f in frames[:4]] + [("stall", 3.0)]
              + [("frame", f) for f in frames[4:8]] + [("unplug", None)])
    calib, model = left_model
    fitted = load_model(model, arm)
    source = _fake_camera(script, frames[0])
    run = track_source(source, make_tracker(fitted, Camera.load(calib, arm)), tmp_path / "o.csv",
                       smoother=fitted.smoother_)
    rows = statuses(tmp_path / "o.csv")
    assert run.ended == "fake-camera: camera disconnected" and run.mode == "online"
    assert rows[:4] == ["ok"] * 4 and rows[-4:] == ["ok"] * 4
    assert rows[4:-4] == ["no_frame"] * len(rows[4:-4]) and 5 <= len(rows[4:-4]) <= 7
    with open(tmp_path / "o.csv", newline="") as f:
        stamps = [float(r["timestamp_s"]) for r in csv.DictReader(f)]
    assert np.all(np.diff(stamps) > 0)  # the silent rows' times run on between the frames


def test_a_signal_waits_for_native_threads_that_write_into_python_arrays():
    """Inside ``signals_held`` a signal is held until the block ends, then raised as it would
    have been (a parallel KD-tree query's threads otherwise outlive their arrays: a segfault)."""
    from o3dtrack.runtime.signals import Terminated, signals_held

    def terminate(signum, frame):
        raise Terminated()

    previous = signal.signal(signal.SIGTERM, terminate)
    done = []
    try:
        with pytest.raises(KeyboardInterrupt):
            with signals_held():
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.05)
                done.append("int")
        with pytest.raises(Terminated):
            with signals_held():
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(0.05)
                done.append("term")
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert done == ["int", "term"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_an_interrupt_python_drops_in_a_weakref_callback_is_raised_at_the_next_step():
    """A signal's handler can run inside a weakref callback or a ``__del__`` (the import
    system's module-lock callback, as a command loads), where Python can only print what it
    raises and drop it: the command ran on. Kept, the interrupt is raised again at the main
    thread's next step, and whatever else such a callback raises goes to the previous hook."""
    import sys
    import weakref

    from o3dtrack.runtime.signals import InterruptsKept, Terminated

    class Node:
        pass

    def raise_in_a_callback(exc):
        node = Node()
        ref = weakref.ref(node, lambda _: (_ for _ in ()).throw(exc))
        del node  # the callback runs here, and what it raised is unraisable
        return ref

    def terminate(signum, frame):
        raise Terminated()

    passed_on, steps = [], []
    previous_hook, previous = sys.unraisablehook, signal.signal(signal.SIGTERM, terminate)
    sys.unraisablehook = InterruptsKept(lambda unraisable: passed_on.append(unraisable.exc_type))
    try:
        for exc, caught in [(KeyboardInterrupt(), KeyboardInterrupt), (Terminated(), Terminated)]:
            with pytest.raises(caught):
                raise_in_a_callback(exc)
                for step in range(50):
                    steps.append(step)
                    time.sleep(0.01)
        raise_in_a_callback(ValueError("not an interrupt"))
    finally:
        sys.unraisablehook = previous_hook
        signal.signal(signal.SIGTERM, previous)
    assert len(steps) < 40, "the interrupt was raised late"
    assert passed_on == [ValueError]


@pytest.mark.parametrize("interrupt", ["KeyboardInterrupt", "Terminated"])
def test_an_interrupt_as_the_options_are_parsed_is_not_clicks_abort(monkeypatch, capsys,
                                                                     interrupt):
    """Outside a command (as click parses the options) click itself would make an interrupt its
    own "Aborted!", status 1: the entry point raises it, to end in its own line and status.
    A usage error keeps click's message and status 2."""
    import sys

    from o3dtrack.cli import _run
    from o3dtrack.cli.main import cli
    from o3dtrack.runtime import signals

    def interrupted(*args, **kwargs):
        raise getattr(signals, interrupt, KeyboardInterrupt)()

    monkeypatch.setattr(sys, "argv", ["o3dtrack", "info", "x"])
    with monkeypatch.context() as patch:
        patch.setattr(cli, "make_context", interrupted)
        with pytest.raises(KeyboardInterrupt) as raised:
            _run()
    assert type(raised.value).__name__ == interrupt
    monkeypatch.setattr(sys, "argv", ["o3dtrack", "info", "--no-such-option"])
    assert _run() == 2 and "No such option '--no-such-option'" in capsys.readouterr().err


def test_a_signal_while_numba_compiles_waits_for_the_compiler():
    """LLVM calls back into Python while Numba compiles, and an interrupt raised in that
    callback is swallowed (a lost Ctrl-C, or a crash): the kernels hold the signal while the
    compiler lock is held, and raise it once the lock is let go."""
    from numba.core import event

    import o3dtrack.arm.kernels  # noqa: F401  (registers the hold)

    event.start_event("numba:compiler_lock")
    event.start_event("numba:compiler_lock")  # the lock is re-entered as functions compile
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(0.05)
    event.end_event("numba:compiler_lock")
    time.sleep(0.05)
    with pytest.raises(KeyboardInterrupt):
        event.end_event("numba:compiler_lock")
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_signal_inside_a_compiled_dependency_import_waits_for_the_import(tmp_path, monkeypatch):
    """An interrupt raised inside a pybind11 module's initialisation leaves it half made, and its
    teardown then changes the exit status: under the command line's import hook the package
    imports to its end, and the interrupt is raised after."""
    from o3dtrack.runtime.signals import HeldImports

    package = tmp_path / "slowdep"
    package.mkdir()
    (package / "__init__.py").write_text(
        "import os, signal, sys, time\n"
        "os.kill(os.getpid(), signal.SIGINT)\n"
        "time.sleep(0.05)\n"
        "from slowdep import part\n"
        "open(os.environ['SLOWDEP_DONE'], 'w').close()\n")
    (package / "part.py").write_text("")
    monkeypatch.syspath_prepend(str(tmp_path))

    def imported(done):
        monkeypatch.setenv("SLOWDEP_DONE", str(done))
        with pytest.raises(KeyboardInterrupt):
            import slowdep  # noqa: F401
        for name in ("slowdep", "slowdep.part"):
            sys.modules.pop(name, None)
        return done.exists()

    assert not imported(tmp_path / "bare")  # without the hook the import stops half way
    hook = HeldImports(["slowdep"]).install()
    try:
        assert imported(tmp_path / "held")
    finally:
        hook.remove()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_python_m_keeps_its_status_after_an_exec_saw_ctrl_c(tmp_path):
    """CPython marks a process as killed by Ctrl-C once a KeyboardInterrupt has left a string
    run by exec() (SciPy's imports run that way), even if it was caught, and ``python -m`` then
    ends by SIGINT whatever status the command gave."""
    (tmp_path / "execkeyint.py").write_text(
        "import runpy, sys\n"
        "import o3dtrack.sim.simulate\n"  # imports that run exec() would clear the mark
        "try:\n"
        "    exec('raise KeyboardInterrupt')\n"
        "except KeyboardInterrupt:\n"
        "    pass\n"
        "sys.argv = ['o3dtrack', '--version']\n"
        "runpy.run_module('o3dtrack', run_name='__main__', alter_sys=True)\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), *sys.path]))
    done = subprocess.run([sys.executable, "-m", "execkeyint"], env=env, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, (done.returncode, done.stderr)
    assert "o3dtrack" in done.stdout


@pytest.mark.parametrize("after, sig, code, said", [(0.3, *SIGNALS[0]),
                                                    ("train graph: fit", *SIGNALS[1])],
                         ids=["starting-Ctrl-C", "fitting-SIGTERM"])
def test_a_signal_during_train_leaves_no_half_model(rig_runs, left_model, tmp_path, sig, code,
                                                    said, after):
    """Ctrl-C or SIGTERM while ``train graph`` starts or works: its status, one line, and no
    model directory that looks whole (the manifest, which makes a folder a model, is written
    last). ``after``: seconds from the start, or what the progress shows when the fits begin
    (a fixed time would race a fast machine to the end)."""
    import fcntl
    import pty
    import struct
    import termios

    calib, _ = left_model
    out = tmp_path / "graph"
    # stderr on a terminal (of 100 columns), where the progress bars are drawn
    leader, follower = pty.openpty()
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    process = subprocess.Popen(
        [sys.executable, "-m", "o3dtrack", "train", "graph", "--train",
         str(rig_runs / "train" / "left"), "--calib", str(calib), "-o", str(out)],
        stderr=follower)
    os.close(follower)

    def read(until=None, seconds=60):
        seen, deadline = b"", time.monotonic() + seconds
        while (until is None or until.encode() not in seen) and time.monotonic() < deadline:
            try:
                chunk = os.read(leader, 1024)
            except OSError:  # the process closed the terminal
                break
            if not chunk:
                break
            seen += chunk
        return seen.decode(errors="replace")

    try:
        if isinstance(after, str):
            shown = read(until=after)
        else:
            time.sleep(after)
            shown = ""
        assert process.poll() is None, "train ended before it could be stopped"
        process.send_signal(sig)
        process.wait(timeout=60)
        err = shown + read()
    finally:
        os.close(leader)
    assert process.returncode == code, err
    assert "Traceback" not in err and err.strip().splitlines()[-1].endswith(said)
    assert not (out / "manifest.json").exists()
