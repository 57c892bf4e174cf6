
import numpy as np
import pytest

from o3dtrack.errors import CalibrationError
from o3dtrack.io.recording import Recording
from o3dtrack.vision.calibration import (
    Calibration,
    calibrate,
    pose_error,
    still_segments,
    still_view,
)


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
def test_calibration_meets_the_target(rig_runs, arm, train_backgrounds, camera, use_background):
    rec, still = views(rig_runs, camera, train_backgrounds[camera] if use_background else None)
    calib = calibrate(still, arm, camera=camera)
    assert calib.details["method"] == ("background" if use_background else "pose difference")
    R = calib.cam2robot[:3, :3]
    assert abs(np.linalg.det(R) - 1) < 1e-9 and np.allclose(R.T @ R, np.eye(3), atol=1e-9)
    rotation, origin, workspace = pose_error(calib.cam2robot, rec.cam2robot)
    # the target, 0.5 deg and 3 mm, is for full runs (0.2-0.5 deg and 1-2 mm there); the short
    # runs' fewer frames a pose allow 0.8 deg, and a broken calibration errs by 2 deg or 10 mm
    assert rotation < 0.8
    assert origin < 0.003
    assert 0 < calib.residual_mm < 8


def test_same_files_give_the_same_calibration(rig_runs, arm, train_backgrounds):
    _, still = views(rig_runs, "right", train_backgrounds["right"])
    first, second = calibrate(still, arm), calibrate(still, arm)
    np.testing.assert_array_equal(first.cam2robot, second.cam2robot)


@pytest.mark.slow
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
