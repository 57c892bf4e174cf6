"""``o3dtrack convert``, and ROS bags tracked as their frame folders are: a realsense-ros bag in
each format, written from a simulated run, tracks to the same angles as the folder it came from;
a frame folder round-trips through a .db3; a stopped conversion leaves a folder that reads."""

import csv

import numpy as np
import pytest

from o3dtrack.errors import SourceError
from o3dtrack.io.recording import Recording
from o3dtrack.io.sources import FolderSource

from conftest import run_cli

pytest.importorskip("rosbags")


def _angles(path):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return [(r["status"], [r[k] for k in r if k.endswith("_deg")]) for r in rows]


@pytest.mark.parametrize("suffix", [".bag", ".db3", ".mcap"])
def test_a_realsense_ros_bag_tracks_to_the_angles_of_its_frame_folder(rig_runs, left_model,
                                                                      tmp_path, suffix):
    calib, model = left_model
    folder = rig_runs / "test" / "left"
    bag = tmp_path / ("test" + suffix)
    run_cli("convert", folder, "-o", bag)
    run_cli("track", folder, "--calib", calib, "--model", model, "-o", tmp_path / "folder.csv")
    run_cli("track", bag, "--calib", calib, "--model", model, "-o", tmp_path / "bag.csv")
    from_folder, from_bag = _angles(tmp_path / "folder.csv"), _angles(tmp_path / "bag.csv")
    assert len(from_bag) == len(from_folder) == len(Recording(folder))
    assert sum(status == "ok" for status, _ in from_bag) >= len(from_bag) - 1
    assert from_bag == from_folder  # the same depth in, the same angles out, to the digit


def test_a_frame_folder_round_trips_through_a_db3(rig_runs, tmp_path):
    source = rig_runs / "test" / "left"
    run_cli("convert", source, "-o", tmp_path / "run.db3")
    _, out, _ = run_cli("convert", tmp_path / "run.db3", "-o", tmp_path / "back")
    original, back = Recording(source), Recording(tmp_path / "back")
    assert f"{len(original)} frames" in out
    assert len(back) == len(original)
    np.testing.assert_allclose(back.K, original.K, atol=1e-9)
    assert (back.width, back.height, back.depth_scale) == (original.width, original.height, 1000.0)
    np.testing.assert_allclose(back.timestamps, original.timestamps, atol=1e-6)
    assert back.fps == pytest.approx(1 / np.median(np.diff(original.timestamps)), rel=1e-3)
    for i in range(len(original)):
        a, b = original.frame(i, mask=False), back.frame(i, mask=False)
        np.testing.assert_array_equal(b.depth, a.depth)
        np.testing.assert_array_equal(b.color, a.color)  # PNG keeps the colour it was given


def test_a_robot_log_is_attached_and_a_bad_one_refused_before_anything_is_written(rig_runs,
                                                                                  tmp_path):
    folder = rig_runs / "test" / "left"
    run_cli("convert", folder, "-o", tmp_path / "run.mcap")
    run_cli("convert", tmp_path / "run.mcap", "-o", tmp_path / "with_log",
            "--robot-log", folder / "robot_state.csv")
    back = Recording(tmp_path / "with_log")
    np.testing.assert_allclose(back.robot_state[1], Recording(folder).robot_state[1])
    bad = tmp_path / "bad.csv"
    bad.write_text("timestamp_s,alpha0_deg\n0,1\n")
    code, _, err = run_cli("convert", tmp_path / "run.mcap", "-o", tmp_path / "refused",
                           "--robot-log", bad, check=False)
    assert code == 1 and len(err.strip().splitlines()) == 1 and "bad.csv" in err
    assert not (tmp_path / "refused").exists()


def test_a_stopped_conversion_leaves_a_folder_that_reads(rig_runs, tmp_path):
    from o3dtrack.io.convert import convert

    class StopsAfter(FolderSource):
        def __iter__(self):
            for k, frame in enumerate(super().__iter__()):
                if k == 5:
                    raise KeyboardInterrupt
                yield frame

    source = StopsAfter(rig_runs / "test" / "left", color=True, read_ahead=0)
    with pytest.raises(KeyboardInterrupt):
        convert(source, tmp_path / "part")
    part = Recording(tmp_path / "part")
    assert len(part) == 5 and len(part.timestamps) == 5
    np.testing.assert_array_equal(part.frame(4, mask=False).depth,
                                  Recording(rig_runs / "test" / "left").frame(4).depth)


def test_convert_refuses_what_it_cannot_do_in_one_line(rig_runs, tmp_path):
    folder = rig_runs / "test" / "left"
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    for args, code in [
        ((folder, "-o", tmp_path / "full"), 1),
        (("realsense", "-o", tmp_path / "live"), 2),
        ((folder, "-o", tmp_path / "a.bag", "--robot-log", folder / "robot_state.csv"), 2),
        ((tmp_path / "missing.bag", "-o", tmp_path / "x"), 1),
    ]:
        got, _, err = run_cli("convert", *args, check=False)
        assert got == code, err
        assert err.strip() and "Traceback" not in err
    with pytest.raises(SourceError, match="exists already"):
        from o3dtrack.io.rosbag import write_ros_bag

        (tmp_path / "there.db3").write_text("")
        write_ros_bag(tmp_path / "there.db3", [])


def test_a_camera_calibrates_from_its_bags_as_from_its_folders(rig_runs, left_model, tmp_path):
    """The hold and training runs as realsense-ros bags, the hold's robot log given beside its
    bag: the camera pose the frame folders give, named after the bag. (Not to the digit: a
    folder's JPEG colour is decoded at half size for the background's grey level, a bag's
    colour is not.)"""
    import json

    from o3dtrack.vision.calibration import pose_error

    folder_calib, _ = left_model
    hold, train = rig_runs / "hold" / "left", rig_runs / "train" / "left"
    run_cli("convert", hold, "-o", tmp_path / "left.bag")
    run_cli("convert", train, "-o", tmp_path / "train.mcap")
    run_cli("calibrate", tmp_path / "left.bag", "--robot-log", hold / "robot_state.csv",
            "--background", tmp_path / "train.mcap", "-o", tmp_path / "left.json",
            "--frames", "6")
    from_bags = json.loads((tmp_path / "left.json").read_text())
    from_folders = json.loads(folder_calib.read_text())
    assert from_bags["camera"] == "left"
    truth = np.asarray(json.loads((hold / "camera_pose.json").read_text())["cam2robot"])
    rot_deg, origin_m, _ = pose_error(np.asarray(from_bags["cam2robot"]),
                                      np.asarray(from_folders["cam2robot"]))
    assert rot_deg < 0.05 and origin_m < 0.5e-3, (rot_deg, origin_m)
    rot_deg, origin_m, _ = pose_error(np.asarray(from_bags["cam2robot"]), truth)
    assert rot_deg < 1.0 and origin_m < 5e-3, (rot_deg, origin_m)
    code, _, err = run_cli("calibrate", tmp_path / "left.bag", "--robot-log",
                           hold / "robot_state.csv", "--robot-log", hold / "robot_state.csv",
                           "-o", tmp_path / "two.json", check=False)
    assert code == 2 and "one --robot-log per recording" in err


def test_frames_out_of_time_order_are_left_out_and_counted(rig_runs, tmp_path):
    from dataclasses import replace

    from o3dtrack.io.rosbag import write_ros_bag

    rec = Recording(rig_runs / "test" / "left")
    frames = [rec.frame(i, mask=False) for i in range(len(rec))]
    frames[3] = replace(frames[3], timestamp=frames[2].timestamp)  # a repeated header stamp
    write_ros_bag(tmp_path / "run.db3", frames)
    _, out, _ = run_cli("convert", tmp_path / "run.db3", "-o", tmp_path / "back")
    back = Recording(tmp_path / "back")
    assert len(back) == len(rec) - 1 and "1 frames left out" in out
    np.testing.assert_array_equal(back.frame(3, mask=False).depth, frames[4].depth)
