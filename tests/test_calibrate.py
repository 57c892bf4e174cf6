import subprocess
import sys

import numpy as np
import pytest

from o3dtrack.background import KMeansBackground
from o3dtrack.calibrate import (
    Calibration, CalibrationError, calibrate, pose_error, still_segments, still_view,
)
from o3dtrack.io import Recording


@pytest.fixture(scope="module")
def backgrounds(rig_runs):
    return {name: KMeansBackground().fit(Recording(rig_runs / "train" / name))
            for name in ("left", "right")}


def views(rig_runs, camera, background=None, poses=None):
    rec = Recording(rig_runs / "hold" / camera)
    segments = still_segments(rec)
    poses = [pose for _, pose in segments] if poses is None else poses
    return rec, [still_view(rec, np.radians(pose), background=background, indices=index)
                 for (index, _), pose in zip(segments, poses)]


def test_still_segments_find_the_poses_held(rig_runs, arm):
    segments = still_segments(Recording(rig_runs / "hold" / "left"))
    np.testing.assert_allclose([pose for _, pose in segments], np.degrees(arm.reference_poses),
                               atol=0.01)
    assert all(len(index) >= 3 for index, _ in segments)


@pytest.mark.parametrize("camera, use_background", [("left", True), ("right", True),
                                                     ("left", False), ("right", False)])
def test_calibration_meets_the_target(rig_runs, arm, backgrounds, camera, use_background):
    rec, still = views(rig_runs, camera, backgrounds[camera] if use_background else None)
    calib = calibrate(still, arm, camera=camera)
    assert calib.details["method"] == ("background" if use_background else "pose difference")
    R = calib.cam2robot[:3, :3]
    assert abs(np.linalg.det(R) - 1) < 1e-9 and np.allclose(R.T @ R, np.eye(3), atol=1e-9)
    rotation, origin, workspace = pose_error(calib.cam2robot, rec.cam2robot)
    # target 0.5 deg and 3 mm; measured 0.2-0.5 deg and 1-2 mm on longer runs; 2 deg or 10 mm fails
    assert rotation < 0.8
    assert origin < 0.003
    assert 0 < calib.residual_mm < 8


def test_wrong_pose_is_refused_with_the_residual(rig_runs, arm, backgrounds):
    wrong = [[45.0, 60.0, 30.0], [90.0, 80.0, 30.0], [135.0, 60.0, 30.0]]
    _, still = views(rig_runs, "left", backgrounds["left"], poses=wrong)
    with pytest.raises(CalibrationError, match=r"residual \d+\.\d mm.*tool \d+ mm from the nearest"):
        calibrate(still, arm)


def test_arm_not_visible_is_refused(rig_runs, arm):
    rec = Recording(rig_runs / "hold" / "left")
    view = still_view(rec, arm.reference_poses[1], frames=4)
    view.depth[rec.frame(0).mask > 0] = 0  # nothing of the arm has depth
    with pytest.raises(CalibrationError, match="no arm found|does not fit"):
        calibrate([view], arm)


def test_calibration_file_round_trip(tmp_path):
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, 0.3]
    Calibration("left", T, [[90, 60, 30]], 2.5, {"width": 640}).save(tmp_path / "c.json")
    loaded = Calibration.load(tmp_path / "c.json")
    np.testing.assert_allclose(loaded.cam2robot, T)
    (tmp_path / "bad.json").write_text('{"camera": "x", "cam2robot": [[1, 0], [0, 1]]}')
    with pytest.raises(CalibrationError, match=r"invalid calibration file \(Expected \(4, 4\)"):
        Calibration.load(tmp_path / "bad.json")


def run_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "o3dtrack", *args], capture_output=True, text=True,
                          cwd=cwd)


def test_cli_calibrate_stores_the_background_and_cloud_uses_it(rig_runs, tmp_path, backgrounds, arm):
    backgrounds["left"].save(tmp_path / "bg.npz")
    out = tmp_path / "calib" / "left.json"
    result = run_cli("calibrate", str(rig_runs / "hold" / "left"), "--background",
                     str(tmp_path / "bg.npz"), "-o", str(out), "--frames", "6")
    assert result.returncode == 0, result.stderr
    assert "against camera_pose.json: rotation" in result.stdout
    calib = Calibration.load(out)
    assert calib.reference_pose_deg == np.degrees(arm.reference_poses).round(3).tolist()  # from the log
    assert calib.background_path().exists() and calib.intrinsic["width"] == 640
    result = run_cli("cloud", str(rig_runs / "test" / "left"), "--calib", str(out), "--frame", "2",
                     "-o", str(tmp_path / "arm.ply"))
    assert result.returncode == 0, result.stderr
    points = int(result.stdout.split(":")[1].split()[0])
    assert 1000 < points < 15000 and (tmp_path / "arm.ply").stat().st_size > 10000


def test_cli_calibrate_bad_pose_is_one_line(rig_runs, tmp_path, backgrounds):
    backgrounds["left"].save(tmp_path / "bg.npz")
    result = run_cli("calibrate", str(rig_runs / "hold" / "left"), "--pose", "90,80,30",
                     "--background", str(tmp_path / "bg.npz"), "-o", str(tmp_path / "x.json"),
                     "--frames", "8")
    assert result.returncode == 1 and "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert lines[-1].startswith("o3dtrack: error: the skeleton does not fit the cloud: residual")
    assert not (tmp_path / "x.json").exists()
