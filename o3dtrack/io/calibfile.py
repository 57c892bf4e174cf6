"""A calibration file (``calib/<camera>.json``, its fields on the docs' file formats page) read as
plain values, and its camera pose written out for ROS: the arguments of tf2's
``static_transform_publisher``, a tf YAML, or JSON.

The pose written is ``cam2robot``: the camera's pose in the robot frame, which is what a ROS
transform from the parent frame (the robot's base) to the child frame (the camera) holds. Both
keep metres, so the translation goes out as it is stored. The camera frame is the one the
depth was read in: x right, y down, z ahead, which is ROS's optical frame convention.

This reader needs neither Open3D nor the vision layer, so ``o3dtrack info`` and ``o3dtrack
export-calib`` run without them; ``o3dtrack.vision.calibration.Calibration`` is the full
calibration, for tracking.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from o3dtrack.errors import CalibrationError

#: The keys that make a JSON file a calibration file.
CALIBRATION_KEYS = ("camera", "cam2robot", "residual_mm")
#: What ``export-calib`` writes: tf2's static_transform_publisher arguments, positional (ROS 1;
#: ROS 2 still takes them, with a deprecation warning) or with ROS 2's flags, a tf YAML, JSON.
EXPORT_FORMATS = ("ros-static", "ros2-static", "tf-yaml", "json")
#: ROS's usual names of the robot's base frame and of a RealSense's depth camera frame.
DEFAULT_PARENT = "base_link"
DEFAULT_CHILD = "camera_depth_optical_frame"
#: How far the stored rotation may be from orthogonal (det +1): what the calibration file
#: promises, with room for a file whose numbers were rounded to about seven digits.
_ORTHOGONAL_TOL = 1e-6


def is_calibration(data):
    """Whether a JSON value (a parsed file) has a calibration file's keys."""
    return isinstance(data, dict) and all(k in data for k in CALIBRATION_KEYS)


def read_calibration(path):
    """A calibration file's fields, checked: ``cam2robot`` as a (4, 4) float array, metres,
    ``residual_mm`` a float; the rest as stored.

    Raises
    ------
    CalibrationError
        Naming the file: not found, not JSON, keys missing, or ``cam2robot`` not a rigid
        transform.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise CalibrationError(f"{path}: calibration file not found") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise CalibrationError(f"{path}: not a readable JSON file ({exc})") from None
    if not is_calibration(data):
        have = ", ".join(data) if isinstance(data, dict) else type(data).__name__
        raise CalibrationError(f"{path}: not a calibration file (expected the keys "
                               f"{', '.join(CALIBRATION_KEYS)}; it has {have or 'none'})")
    data = dict(data)
    data["cam2robot"] = _rigid(data["cam2robot"], path)
    try:
        data["residual_mm"] = float(data["residual_mm"])
    except (TypeError, ValueError):
        raise CalibrationError(f"{path}: residual_mm {data['residual_mm']!r} is not a number") \
            from None
    return data


def _rigid(value, path):
    try:
        T = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise CalibrationError(f"{path}: cam2robot is not a 4x4 table of numbers") from None
    if T.shape != (4, 4):
        raise CalibrationError(f"{path}: expected (4, 4) cam2robot, got {T.shape}")
    if not np.isfinite(T).all():
        raise CalibrationError(f"{path}: cam2robot holds NaN or infinity")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > _ORTHOGONAL_TOL or np.linalg.det(R) < 0:
        raise CalibrationError(f"{path}: cam2robot's rotation is not a rotation (orthogonal, "
                               "det +1)")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise CalibrationError(f"{path}: cam2robot's last row is {T[3].tolist()}, expected "
                               "[0, 0, 0, 1]")
    return T


def quaternion_from_rotation(R):
    """The unit quaternion (x, y, z, w) of a rotation matrix, ROS's order, with w >= 0.

    Shepperd's method: the largest of the four components comes from the diagonal, the others
    from off-diagonal sums divided by it, so no division is by a small number.

    Parameters
    ----------
    R : array_like, shape (3, 3)

    Returns
    -------
    ndarray, shape (4,)
    """
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        raise ValueError(f"Expected (3, 3) rotation, got {R.shape}")
    trace = np.trace(R)
    largest = int(np.argmax([trace, R[0, 0], R[1, 1], R[2, 2]]))
    if largest == 0:
        w = math.sqrt(max(1.0 + trace, 0.0)) / 2
        q = [(R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w),
             (R[1, 0] - R[0, 1]) / (4 * w), w]
    else:
        i = largest - 1
        j, k = (i + 1) % 3, (i + 2) % 3
        v = math.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 0.0)) / 2
        q = [0.0, 0.0, 0.0, (R[k, j] - R[j, k]) / (4 * v)]
        q[i], q[j], q[k] = v, (R[i, j] + R[j, i]) / (4 * v), (R[i, k] + R[k, i]) / (4 * v)
    q = np.asarray(q) / np.linalg.norm(q)
    return -q if q[3] < 0 else q


def rpy_from_rotation(R):
    """Roll, pitch, yaw (3,), radians, of a rotation matrix, as ROS takes them: about the fixed
    x, then y, then z axis (``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``). At pitch +-90 deg, where
    roll and yaw turn about one axis, roll is 0."""
    R = np.asarray(R, dtype=float)
    cos_pitch = math.hypot(R[0, 0], R[1, 0])
    pitch = math.atan2(-R[2, 0], cos_pitch)
    if cos_pitch < 1e-9:
        return np.array([0.0, pitch, math.atan2(-R[0, 1], R[1, 1])])
    return np.array([math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])])


def camera_pose(cam2robot):
    """A (4, 4) cam2robot, metres, as numbers to read: ``translation_mm`` (3,),
    ``quaternion_xyzw`` (4,), ``rpy_deg`` (3,) (:func:`rpy_from_rotation`), as lists."""
    T = np.asarray(cam2robot, dtype=float)
    return {"translation_mm": (T[:3, 3] * 1000.0).tolist(),
            "quaternion_xyzw": quaternion_from_rotation(T[:3, :3]).tolist(),
            "rpy_deg": np.degrees(rpy_from_rotation(T[:3, :3])).tolist()}


def check_frame_id(name, what):
    """Return ``name`` as a ROS frame id, or raise CalibrationError: one word, no spaces or
    quotes (a static_transform_publisher argument, a YAML scalar)."""
    if not name or any(c.isspace() for c in name) or any(c in name for c in "\"'#:,{}[]"):
        raise CalibrationError(f"{what} frame {name!r}: a ROS frame id is one word of letters, "
                               "digits, '_' and '/'")
    return name


def export_calibration(calibration, fmt, *, parent=DEFAULT_PARENT, child=DEFAULT_CHILD):
    """A calibration's camera pose as text for ROS, ending in a newline.

    Parameters
    ----------
    calibration : dict
        What :func:`read_calibration` returns.
    fmt : one of :data:`EXPORT_FORMATS`
        ``ros-static``: ``x y z qx qy qz qw parent child``, the positional arguments of
        ``static_transform_publisher`` (tf2_ros on ROS 1; ROS 2 takes them too, deprecated).
        ``ros2-static``: the same with ROS 2's flags (``--x ... --frame-id parent
        --child-frame-id child``).
        ``tf-yaml``: a ``geometry_msgs/TransformStamped`` as YAML (header.frame_id,
        child_frame_id, transform.translation, transform.rotation). ``json``: the frames, the
        translation (metres), the quaternion and the 4x4 matrix, with the camera and residual.
    parent, child : str
        The frame ids: the robot's base and the camera.

    Returns
    -------
    str
        Translation in metres, quaternion (x, y, z, w), both as exact as a float prints.
    """
    if fmt not in EXPORT_FORMATS:
        raise CalibrationError(f"unknown format {fmt!r} (expected {', '.join(EXPORT_FORMATS)})")
    parent, child = check_frame_id(parent, "parent"), check_frame_id(child, "child")
    if parent == child:
        raise CalibrationError(f"the parent and child frames are both {parent!r}")
    T = calibration["cam2robot"]
    xyz = [float(v) for v in T[:3, 3]]
    q = [float(v) for v in quaternion_from_rotation(T[:3, :3])]
    if fmt == "ros-static":
        return " ".join([*map(repr, xyz + q), parent, child]) + "\n"
    if fmt == "ros2-static":
        flags = [f"--{name} {value!r}" for name, value in zip(("x", "y", "z", "qx", "qy", "qz",
                                                                "qw"), xyz + q)]
        return " ".join([*flags, f"--frame-id {parent}", f"--child-frame-id {child}"]) + "\n"
    if fmt == "json":
        return json.dumps({"parent_frame": parent, "child_frame": child,
                           "translation_m": dict(zip("xyz", xyz)),
                           "rotation_xyzw": dict(zip("xyzw", q)),
                           "cam2robot": T.tolist(), "camera": calibration["camera"],
                           "residual_mm": calibration["residual_mm"]}, indent=2) + "\n"
    lines = [f"# {calibration['camera']}'s pose in the robot frame (cam2robot), from o3dtrack's "
             "calibration",
             f"# residual {calibration['residual_mm']:g} mm; translation in metres, rotation a "
             "unit quaternion",
             "header:", f"  frame_id: {parent}", f"child_frame_id: {child}", "transform:",
             "  translation:", *(f"    {k}: {v!r}" for k, v in zip("xyz", xyz)),
             "  rotation:", *(f"    {k}: {v!r}" for k, v in zip("xyzw", q))]
    return "\n".join(lines) + "\n"

