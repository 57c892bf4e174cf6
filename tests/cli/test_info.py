"""``info`` on each input a command takes, as lines and as JSON, against what made it (the
simulator's runs, the files the fixtures wrote), and ``evaluate --json`` against errors put into a
tracker CSV on purpose."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from o3dtrack.io.recording import Recording, read_robot_log

from conftest import run_cli

#: What conftest's ``rig_runs`` simulates for ``test/``: 12 frames at 0.1 FPS, by each of the
#: default rig's D435s at 640x480.
TEST_FRAMES, TEST_FPS, SIZE = 12, 0.1, (640, 480)


def info_json(path):
    _, out, _ = run_cli("info", path, "--json")
    assert len(out.splitlines()) == 1  # one object, one line
    return json.loads(out)


def _check_recording(d, path, rec):
    assert d["kind"] == "frame folder" and d["path"] == str(path)
    assert d["frames"] == TEST_FRAMES == len(rec)
    assert (d["width"], d["height"]) == SIZE
    # the frame times are the simulator's, jittered by under a millisecond
    assert d["fps"] == pytest.approx(TEST_FPS, rel=1e-3)
    assert d["duration_s"] == pytest.approx((TEST_FRAMES - 1) / TEST_FPS, abs=0.01)
    log_t, _ = read_robot_log(path / "robot_state.csv")
    assert d["robot_log"]["rows"] == len(log_t) and d["robot_log"]["frames_outside"] == 0
    assert d["robot_log"]["start_s"] == pytest.approx(log_t[0])
    assert d["camera_pose"] and d["masks"]
    assert d["fx"] == pytest.approx(rec.K[0, 0]) and d["cy"] == pytest.approx(rec.K[1, 2])


def test_info_on_a_frame_folder(rig_runs):
    path = rig_runs / "test" / "left"
    rec = Recording(path)
    _check_recording(info_json(path), path, rec)
    _, out, _ = run_cli("info", path)
    assert f"{TEST_FRAMES} frames, 640x480, fx=384.0" in out and "camera pose: yes; masks: yes" in out
    assert f"{TEST_FPS:.2f} FPS" in out


def test_info_on_a_folder_of_cameras_lists_them(rig_runs):
    path = rig_runs / "test"
    d = info_json(path)
    assert d["kind"] == "camera folder"
    assert [c["name"] for c in d["cameras"]] == ["left", "right"]
    for camera in d["cameras"]:
        _check_recording(camera, path / camera["name"], Recording(path / camera["name"]))
    _, out, _ = run_cli("info", path)
    assert out.splitlines()[0].endswith("folder of 2 cameras (left, right)")


def test_info_on_a_realsense_db3(rig_runs, tmp_path):
    pytest.importorskip("pyrealsense2")
    from o3dtrack.io.sources import write_db3

    rec = Recording(rig_runs / "test" / "left")
    write_db3(tmp_path / "run.db3", list(rec), fps=30)
    d = info_json(tmp_path / "run.db3")
    assert d["kind"] == "realsense file" and d["container"] == "ROS2 .db3"
    assert d["frames"] == len(rec) and (d["width"], d["height"]) == SIZE and d["fps"] == 30
    assert {s["stream"]: s["format"] for s in d["streams"]} == {"depth": "z16", "color": "rgb8"}
    assert d["depth_scale"] == rec.depth_scale
    # the depth frames keep the recording's times (the SDK stores milliseconds)
    assert d["duration_s"] == pytest.approx(rec.timestamps[-1] - rec.timestamps[0], abs=1e-3)
    _, out, _ = run_cli("info", tmp_path / "run.db3")
    assert f"{len(rec)} frames, 640x480" in out and "depth: 640x480 z16 at 30 FPS" in out


@pytest.mark.parametrize("name, kind", [("run.bag", "ROS1 .bag"), ("run.db3", "ROS2 .db3"),
                                        ("run.mcap", "ROS2 MCAP")])
def test_info_on_a_realsense_ros_bag(rig_runs, tmp_path, name, kind):
    from o3dtrack.io.rosbag import write_ros_bag

    rec = Recording(rig_runs / "test" / "left")
    path = tmp_path / name
    write_ros_bag(path, list(rec))
    d = info_json(path)
    assert (d["kind"], d["container"]) == ("ros bag", kind)
    assert d["frames"] == len(rec) and (d["width"], d["height"]) == SIZE
    assert d["fps"] == pytest.approx(TEST_FPS, rel=1e-3)
    assert {t["name"]: t["count"] for t in d["topics"]}[d["depth_topic"]] == len(rec)
    _, out, _ = run_cli("info", path)
    assert out.startswith(f"{path}: {kind}, {len(rec)} frames, 640x480 at {TEST_FPS:.2f} FPS")


def test_info_on_a_calibration_file(rig_runs, left_model):
    calib_path, _ = left_model
    stored = json.loads(calib_path.read_text())
    T = np.asarray(stored["cam2robot"])
    d = info_json(calib_path)
    assert d["kind"] == "calibration" and d["camera"] == "left"
    assert d["residual_mm"] == stored["residual_mm"]
    np.testing.assert_allclose(d["translation_mm"], T[:3, 3] * 1000, atol=1e-9)
    np.testing.assert_allclose(Rotation.from_quat(d["quaternion_xyzw"]).as_matrix(), T[:3, :3],
                               atol=1e-9)
    np.testing.assert_allclose(Rotation.from_euler("xyz", d["rpy_deg"], degrees=True).as_matrix(),
                               T[:3, :3], atol=1e-9)
    assert d["background"] == {"file": "left.background.npz", "found": True}
    # the camera it says is where the simulator put it, to the calibration's accuracy
    truth = Recording(rig_runs / "hold" / "left").cam2robot
    assert np.linalg.norm(np.asarray(d["translation_mm"]) - truth[:3, 3] * 1000) < 5.0
    _, out, _ = run_cli("info", calib_path)
    assert f"residual {stored['residual_mm']:.2f} mm" in out and "left.background.npz" in out


def test_info_reads_a_calibrations_pose_as_written(tmp_path):
    """A hand-made calibration of a known pose: the roll, pitch and yaw it was made from come
    back, and the translation in millimetres."""
    rpy_deg, t_m = [10.0, -20.0, 30.0], [0.5, -0.2, 0.4]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy_deg, degrees=True).as_matrix()
    T[:3, 3] = t_m
    path = tmp_path / "cam.json"
    path.write_text(json.dumps({"camera": "cam", "cam2robot": T.tolist(), "residual_mm": 2.5,
                                "reference_pose_deg": [[90, 60, 30]], "intrinsic": {}}))
    d = info_json(path)
    np.testing.assert_allclose(d["rpy_deg"], rpy_deg, atol=1e-9)
    np.testing.assert_allclose(d["translation_mm"], np.array(t_m) * 1000, atol=1e-9)
    assert d["residual_mm"] == 2.5 and d["background"] is None


def test_info_on_a_model_directory(rig_runs, left_model):
    calib_path, model_path = left_model
    manifest = json.loads((model_path / "manifest.json").read_text())
    d = info_json(model_path)
    assert d["kind"] == "model" and d["model_kind"] == "graph" and not d["fused"]
    assert d["recordings"] == [str(rig_runs / "train" / "left")]
    assert d["calibrations"] == [str(calib_path)]
    assert 0 < d["frames"] <= len(Recording(rig_runs / "train" / "left"))
    assert d["frames"] == manifest["training"]["frames"]
    assert d["training_error_deg"] == manifest["training"]["train_mae_deg_corrected"]
    assert d["validation_error_deg"] is None
    _, out, _ = run_cli("info", model_path)
    assert out.startswith(f"{model_path}: graph model") and f"({d['frames']} frames)" in out


def test_info_on_a_cnn_model_gives_its_validation_error(tmp_path):
    (tmp_path / "cnn").mkdir()
    manifest = {"kind": "cnn", "format": 1, "o3dtrack_version": "0.4.0", "best_epoch": 7,
                "best_val_mae_deg": [1.25, 2.5, 3.75],
                "training": {"recordings": ["a/left", "a/right"], "calibrations": ["l", "r"],
                             "frames": 321, "fused": True}}
    (tmp_path / "cnn" / "manifest.json").write_text(json.dumps(manifest))
    d = info_json(tmp_path / "cnn")
    assert d["model_kind"] == "cnn" and d["validation_error_deg"] == [1.25, 2.5, 3.75]
    assert d["recordings"] == ["a/left", "a/right"] and d["frames"] == 321 and d["fused"]
    _, out, _ = run_cli("info", tmp_path / "cnn")
    assert "validation error per angle: 1.25, 2.50, 3.75 deg (best epoch 7)" in out


def _error_line(path, *args):
    code, out, err = run_cli("info", path, *args, check=False)
    assert code == 1 and out == "" and len(err.strip().splitlines()) == 1
    return err.strip()


def test_info_on_anything_else_says_what_it_reads_in_one_line(rig_runs, tmp_path):
    assert _error_line(tmp_path / "nothing").endswith("nothing: not found (expected a frame "
                                                      "folder, a folder of cameras, a RealSense "
                                                      "or ROS .bag, .db3 or .mcap, a calibration "
                                                      ".json or a model directory)")
    (tmp_path / "notes.txt").write_text("hello")
    assert "notes.txt: not an input o3dtrack reads (expected a frame folder" in \
        _error_line(tmp_path / "notes.txt", "--json")
    (tmp_path / "empty").mkdir()
    assert "empty: no intrinsic.json, manifest.json or camera folders in it" in \
        _error_line(tmp_path / "empty")
    # the folder above the runs: it names them
    assert _error_line(rig_runs).endswith("a folder of runs (hold, test, train), each a folder of "
                                          "cameras: run info on one of them")
    (tmp_path / "other.json").write_text('{"width": 640}')
    assert "other.json: not a calibration file (it has width" in _error_line(tmp_path / "other.json")
    (tmp_path / "bad.json").write_text("{")
    assert "bad.json: not a readable JSON file" in _error_line(tmp_path / "bad.json")


def test_info_on_a_broken_camera_of_a_folder_describes_the_others(rig_runs, tmp_path):
    import shutil

    shutil.copytree(rig_runs / "test" / "left", tmp_path / "run" / "left")
    (tmp_path / "run" / "right").mkdir()
    (tmp_path / "run" / "right" / "intrinsic.json").write_text("{}")
    d = info_json(tmp_path / "run")
    left, right = d["cameras"]
    assert left["frames"] == TEST_FRAMES and "error" not in left
    assert right["error"].endswith("intrinsic.json: missing keys width, height, intrinsic_matrix")


def _tracker_csv(path, rec, arm, offset_deg, miss):
    """A tracker CSV of the recording's true angles plus ``offset_deg``, frame ``miss`` lost."""
    truth, _ = rec.state_at()
    lines = ["frame,timestamp_s,alpha0_deg,alpha1_deg,alpha2_deg,x_mm,y_mm,z_mm,status,residual_mm"]
    for i, (t, angles) in enumerate(zip(rec.timestamps, truth)):
        if i == miss:
            lines.append(f"{i},{t:.6f},,,,,,,no_arm,")
            continue
        a = angles + offset_deg
        tool = arm.tool_from_angles(np.radians(a)) * 1000
        lines.append(f"{i},{t:.6f},{a[0]:.6f},{a[1]:.6f},{a[2]:.6f},{tool[0]:.6f},{tool[1]:.6f},"
                     f"{tool[2]:.6f},ok,1.0")
    path.write_text("\n".join(lines) + "\n")


def test_evaluate_json_gives_the_metrics_of_its_text(rig_runs, tmp_path, arm):
    truth_path = rig_runs / "test" / "left"
    rec = Recording(truth_path)
    offset = np.array([1.0, -0.5, 0.0])
    _tracker_csv(tmp_path / "t.csv", rec, arm, offset, miss=3)
    _, out, _ = run_cli("evaluate", tmp_path / "t.csv", "--truth", truth_path, "--json")
    m = json.loads(out)
    assert m["frames"] == len(rec) and m["misses"] == 1
    assert m["mae_alpha0_deg"] == pytest.approx(1.0, abs=1e-5)
    assert m["mae_alpha1_deg"] == pytest.approx(0.5, abs=1e-5)
    assert m["mae_alpha2_deg"] == pytest.approx(0.0, abs=1e-5)
    assert m["err_alpha_deg"] == pytest.approx(0.5, abs=1e-5)
    truth_deg, _ = rec.state_at()
    keep = np.arange(len(rec)) != 3
    moved = arm.tool_from_angles(np.radians(truth_deg[keep] + offset)) * 1000
    true_tool = arm.tool_from_angles(np.radians(truth_deg[keep])) * 1000
    assert m["err_pos_mm"] == pytest.approx(np.linalg.norm(moved - true_tool, axis=1).mean(),
                                            abs=1e-4)
    assert m["log_gaps"] == 0 and m["log_outside"] == 0
    _, text, _ = run_cli("evaluate", tmp_path / "t.csv", "--truth", truth_path)
    said = {line.rsplit(None, 2)[0].strip(): float(line.split()[-2]) for line in text.splitlines()[1:]}
    assert said["MAE alpha0"] == pytest.approx(m["mae_alpha0_deg"], abs=0.005)
    assert said["err_pos"] == pytest.approx(m["err_pos_mm"], abs=0.005)


def test_evaluate_json_of_a_run_with_no_scored_frame_has_nulls(rig_runs, tmp_path, arm):
    rec = Recording(rig_runs / "test" / "left")
    lines = ["frame,timestamp_s,alpha0_deg,alpha1_deg,alpha2_deg,x_mm,y_mm,z_mm,status,residual_mm"]
    lines += [f"{i},{t:.6f},,,,,,,no_depth," for i, t in enumerate(rec.timestamps)]
    (tmp_path / "t.csv").write_text("\n".join(lines) + "\n")
    _, out, _ = run_cli("evaluate", tmp_path / "t.csv", "--truth", rig_runs / "test" / "left",
                        "--json")
    m = json.loads(out)
    assert m["misses"] == m["frames"] == len(rec)
    assert m["err_alpha_deg"] is None and m["mae_x_mm"] is None
