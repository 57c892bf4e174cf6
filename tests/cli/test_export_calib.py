"""``export-calib``: each format read back the way ROS reads it gives the calibration's transform
(the camera's pose in the robot frame, metres) again."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import run_cli

yaml = pytest.importorskip("yaml")

#: A pose away from every axis, so that a swapped quaternion order or an inverted transform
#: shows: roll, pitch, yaw in degrees, the translation in metres.
RPY_DEG, T_M = (-113.0, 8.0, 54.7), (0.82, -0.47, 0.45)


@pytest.fixture
def calib(tmp_path):
    """A calibration file of a known camera pose (and that pose, (4, 4), metres)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", RPY_DEG, degrees=True).as_matrix()
    T[:3, 3] = T_M
    path = tmp_path / "left.json"
    path.write_text(json.dumps({"camera": "left", "cam2robot": T.tolist(), "residual_mm": 3.2,
                                "reference_pose_deg": [[90, 60, 30]], "intrinsic": {}}))
    return path, T


def _transform(translation, quaternion_xyzw):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(quaternion_xyzw).as_matrix()
    T[:3, 3] = translation
    return T


def _check(T, expected):
    np.testing.assert_allclose(T[:3, :3], expected[:3, :3], atol=1e-9)
    np.testing.assert_allclose(T[:3, 3], expected[:3, 3], atol=1e-12)


def test_tf_yaml_parses_and_its_quaternion_gives_the_rotation_back(calib):
    path, T = calib
    _, out, _ = run_cli("export-calib", path, "--format", "tf-yaml")
    doc = yaml.safe_load(out)
    assert doc["header"]["frame_id"] == "base_link"
    assert doc["child_frame_id"] == "camera_depth_optical_frame"
    t, q = doc["transform"]["translation"], doc["transform"]["rotation"]
    quaternion = [q["x"], q["y"], q["z"], q["w"]]
    assert np.linalg.norm(quaternion) == pytest.approx(1.0, abs=1e-12) and q["w"] >= 0
    _check(_transform([t["x"], t["y"], t["z"]], quaternion), T)


def test_tf_yaml_of_a_calibrated_camera(left_model):
    calib_path, _ = left_model
    stored = np.asarray(json.loads(calib_path.read_text())["cam2robot"])
    _, out, _ = run_cli("export-calib", calib_path, "--format", "tf-yaml", "--parent", "uarm_base",
                        "--child", "camera_color_optical_frame")
    doc = yaml.safe_load(out)
    assert doc["header"]["frame_id"] == "uarm_base"
    assert doc["child_frame_id"] == "camera_color_optical_frame"
    t, q = doc["transform"]["translation"], doc["transform"]["rotation"]
    _check(_transform([t["x"], t["y"], t["z"]], [q["x"], q["y"], q["z"], q["w"]]), stored)


def test_ros_static_gives_the_publishers_positional_arguments(calib):
    path, T = calib
    _, out, _ = run_cli("export-calib", path, "--format", "ros-static", "--parent", "world")
    words = out.split()
    assert len(words) == 9 and words[7:] == ["world", "camera_depth_optical_frame"]
    numbers = [float(w) for w in words[:7]]
    _check(_transform(numbers[:3], numbers[3:7]), T)


def test_ros2_static_gives_the_publishers_flags(calib):
    path, T = calib
    _, out, _ = run_cli("export-calib", path, "--format", "ros2-static", "--child", "cam")
    words = out.split()
    flags = dict(zip(words[::2], words[1::2]))
    assert len(words) == 18 and flags["--frame-id"] == "base_link"
    assert flags["--child-frame-id"] == "cam"
    numbers = [float(flags[f"--{k}"]) for k in ("x", "y", "z", "qx", "qy", "qz", "qw")]
    _check(_transform(numbers[:3], numbers[3:]), T)


def test_json_round_trips_and_writes_a_file(calib, tmp_path):
    path, T = calib
    _, out, _ = run_cli("export-calib", path, "--format", "json")
    doc = json.loads(out)
    assert (doc["parent_frame"], doc["child_frame"]) == ("base_link", "camera_depth_optical_frame")
    assert doc["camera"] == "left" and doc["residual_mm"] == 3.2
    assert np.array_equal(doc["cam2robot"], T)
    t, q = doc["translation_m"], doc["rotation_xyzw"]
    _check(_transform([t["x"], t["y"], t["z"]], [q["x"], q["y"], q["z"], q["w"]]), T)
    _, written, err = run_cli("export-calib", path, "--format", "json", "-o", tmp_path / "tf.json")
    assert written == "" and (tmp_path / "tf.json").read_text() == out
    assert "tf.json" in err


def test_the_identity_and_half_turns_come_back(tmp_path):
    """Where the quaternion's largest part is w, x, y or z: each branch of its computation."""
    for name, R in (("same", np.eye(3)), ("x", np.diag([1.0, -1.0, -1.0])),
                    ("y", np.diag([-1.0, 1.0, -1.0])), ("z", np.diag([-1.0, -1.0, 1.0]))):
        T = np.eye(4)
        T[:3, :3] = R
        (tmp_path / f"{name}.json").write_text(json.dumps({"camera": name, "cam2robot": T.tolist(),
                                                           "residual_mm": 1.0}))
        _, out, _ = run_cli("export-calib", tmp_path / f"{name}.json", "--format", "ros-static")
        numbers = [float(w) for w in out.split()[:7]]
        _check(_transform(numbers[:3], numbers[3:]), T)


def _error(*args):
    code, out, err = run_cli("export-calib", *args, check=False)
    assert code == 1 and out == "" and len(err.strip().splitlines()) == 1
    return err.strip()


def test_bad_input_is_one_line(calib, rig_runs, tmp_path):
    path, T = calib
    assert _error(tmp_path / "none.json").endswith("none.json: calibration file not found")
    assert "intrinsic.json: not a calibration file (expected the keys camera, cam2robot, " \
        "residual_mm" in _error(rig_runs / "test" / "left" / "intrinsic.json")
    assert "a ROS frame id is one word" in _error(path, "--child", "my camera")
    assert "the parent and child frames are both 'cam'" in _error(path, "--parent", "cam",
                                                                   "--child", "cam")
    mirrored = T.copy()
    mirrored[:3, 0] *= -1
    (tmp_path / "mirror.json").write_text(json.dumps({"camera": "m", "cam2robot": mirrored.tolist(),
                                                      "residual_mm": 1.0}))
    assert "cam2robot's rotation is not a rotation" in _error(tmp_path / "mirror.json")
    (tmp_path / "a_file").write_text("")
    assert "a_file is a file, not a folder" in _error(path, "-o", tmp_path / "a_file" / "tf.yaml")
    run_cli("export-calib", path, "-o", tmp_path / "new" / "folder" / "tf.yaml")  # made for it
    assert (tmp_path / "new" / "folder" / "tf.yaml").is_file()


@pytest.mark.parametrize("name", ["export-calib", "info", "evaluate"])
def test_every_option_has_its_help(name):
    import click

    from o3dtrack.cli.main import cli

    command = cli.commands[name]
    assert all(p.help for p in command.params if isinstance(p, click.Option))
    _, out, _ = run_cli(name, "--help")
    assert out.startswith(f"Usage: o3dtrack {name}")
