"""What a path holds, for ``o3dtrack info``: any input an o3dtrack command takes, told apart by
its content.

:func:`describe` gives a plain dict (JSON-able, :func:`json_text`), whose ``kind`` is one of

- ``frame folder``: a recording folder (``Recording.summary``);
- ``camera folder``: a folder of recording folders, one per camera (what ``simulate`` and
  ``record`` write), each described in ``cameras``;
- ``realsense file``: a librealsense ``.bag`` or ``.db3``: its streams, frames, duration;
- ``ros bag``: a realsense-ros recording (its ``container``: ``ROS1 .bag``, ``ROS2 .db3`` or
  ``ROS2 MCAP``), as ``o3dtrack.io.rosbag.describe`` gives it;
- ``calibration``: a calibration file: its camera, residual, camera pose, background subtractor;
- ``model``: a model directory, from its ``manifest.json``: kind, training data and errors.

:func:`text_lines` renders a description as lines to read.
"""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

from o3dtrack.errors import ModelError, RecordingError, SourceError
from o3dtrack.io import rosbag
from o3dtrack.io.calibfile import camera_pose, is_calibration, read_calibration
from o3dtrack.io.recording import Recording

#: The file that makes a folder a model directory (``o3dtrack.tracking.models``).
MODEL_MANIFEST = "manifest.json"
#: What :func:`describe` reads, for the message on anything else.
EXPECTED = ("a frame folder, a folder of cameras, a RealSense or ROS .bag, .db3 or .mcap, a "
            "calibration .json or a model directory")
#: A played-back file that gives no frame for this long, though not at its end, is taken as
#: ended (the playback source's own timeout); polled at the shorter interval.
_PLAYBACK_SILENCE_MS, _PLAYBACK_POLL_MS = 2000, 50


def describe(path, *, depth_topic=None, color_topic=None):
    """What ``path`` holds, as a dict with ``kind`` and ``path`` (see the module's list);
    ``depth_topic`` and ``color_topic`` pick a ROS bag's topics.

    Raises
    ------
    O3dTrackError
        A missing path, one of none of the kinds read, or a file of a kind read that is
        malformed (the error of that kind's reader).
    """
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: not found (expected {EXPECTED})")
    topics = {"depth_topic": depth_topic, "color_topic": color_topic}
    if path.is_dir():
        return _describe_folder(path, topics)
    suffix = path.suffix.lower()
    if suffix == ".json":
        return _describe_json(path)
    if rosbag.bag_format(path) is not None:
        return describe_bag(path, **topics)
    raise SourceError(f"{path}: not an input o3dtrack reads (expected {EXPECTED})")


def describe_recording(path):
    """A frame folder's description: ``Recording.summary`` with its ``kind`` and ``path``."""
    return {"kind": "frame folder", "path": str(path), **Recording(path).summary()}


def _is_frame_folder(path):
    return (path / "intrinsic.json").is_file() or \
        ((path / "color").is_dir() and (path / "depth").is_dir())


def _describe_folder(path, topics):
    if (path / MODEL_MANIFEST).is_file():
        return describe_model(path)
    if _is_frame_folder(path):
        return describe_recording(path)
    if rosbag.bag_format(path) is not None:
        return describe_bag(path, **topics)
    folders = sorted(p for p in path.iterdir() if p.is_dir())
    cameras = [p for p in folders if _is_frame_folder(p)]
    if cameras:
        return describe_cameras(path, cameras)
    runs = [p.name for p in folders if any(_is_frame_folder(q) for q in p.iterdir() if q.is_dir())]
    if runs:
        raise RecordingError(f"{path}: a folder of runs ({', '.join(runs)}), each a folder of "
                             "cameras: run info on one of them")
    raise RecordingError(f"{path}: no intrinsic.json, manifest.json or camera folders in it "
                         f"(expected {EXPECTED})")


def describe_cameras(path, folders):
    """A folder of cameras: each recording folder in ``folders`` described under its name in
    ``cameras`` (one that cannot be read gets its ``error`` instead)."""
    cameras = []
    for folder in folders:
        try:
            cameras.append({"name": folder.name, **describe_recording(folder)})
        except RecordingError as exc:
            cameras.append({"name": folder.name, "kind": "frame folder", "path": str(folder),
                            "error": str(exc)})
    return {"kind": "camera folder", "path": str(path), "cameras": cameras}


def _describe_json(path):
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise RecordingError(f"{path}: not a readable JSON file ({exc})") from None
    if is_calibration(data):
        return describe_calibration(path)
    if path.name == MODEL_MANIFEST:
        return describe_model(path.parent)
    if path.name == "intrinsic.json":
        return describe_recording(path.parent)
    keys = ", ".join(data) if isinstance(data, dict) else type(data).__name__
    raise RecordingError(f"{path}: not a calibration file (it has {keys or 'no keys'}; a "
                         "calibration has camera, cam2robot, residual_mm)")


def describe_calibration(path):
    """A calibration file: its ``camera``, ``residual_mm``, the poses held, the camera pose
    (``cam2robot`` (4, 4) metres, and ``translation_mm``, ``quaternion_xyzw``, ``rpy_deg``), the
    camera's image size and serial number, how it was fitted (``method``, ``refined`` over a
    training run) and its ``background`` subtractor (``file``, ``found`` beside it; None)."""
    path = Path(path)
    calib = read_calibration(path)
    T = calib["cam2robot"]
    intrinsic = calib.get("intrinsic") or {}
    details = calib.get("details") or {}
    out = {"kind": "calibration", "path": str(path), "camera": calib["camera"],
           "residual_mm": calib["residual_mm"],
           "reference_pose_deg": calib.get("reference_pose_deg"),
           "cam2robot": T.tolist(), **camera_pose(T),
           "width": intrinsic.get("width"), "height": intrinsic.get("height"),
           "serial_number": intrinsic.get("serial_number"),
           "method": details.get("method"), "refined": "refined" in details,
           "background": None}
    if calib.get("background"):
        out["background"] = {"file": calib["background"],
                             "found": (path.parent / calib["background"]).is_file()}
    return out


def describe_model(path):
    """A model directory, from its manifest: ``model_kind`` (graph, cnn), ``format``, the
    o3dtrack that made it, its training data (``recordings``, ``calibrations``, ``frames``),
    ``training_error_deg`` (graph: per angle, after the correction), ``validation_error_deg``
    (cnn: per angle, at the best epoch), the ``members`` of a fused model and where the
    monitor's errors came from."""
    path = Path(path)
    try:
        manifest = json.loads((path / MODEL_MANIFEST).read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ModelError(f"{path}/{MODEL_MANIFEST}: unreadable ({exc})") from None
    if not isinstance(manifest, dict) or "kind" not in manifest:
        raise ModelError(f"{path}/{MODEL_MANIFEST}: no model kind (not a model directory)")
    training = manifest.get("training") or {}
    recordings = training.get("recordings") or ([training["recording"]] if "recording" in training
                                                else [])
    calibrations = training.get("calibrations") or ([training["calibration"]]
                                                    if "calibration" in training else [])
    config = manifest.get("config") or {}
    members = config.get("members") or manifest.get("members") or []
    return {"kind": "model", "path": str(path), "model_kind": manifest["kind"],
            "format": manifest.get("format", 0),
            "o3dtrack_version": manifest.get("o3dtrack_version"),
            "recordings": recordings, "calibrations": calibrations,
            "frames": training.get("frames"), "fused": bool(training.get("fused") or members),
            "members": members,
            "training_error_deg": training.get("train_mae_deg_corrected"),
            "training_error_raw_deg": training.get("train_mae_deg_raw"),
            "validation_error_deg": manifest.get("best_val_mae_deg"),
            "best_epoch": manifest.get("best_epoch"),
            "monitor_errors": manifest.get("monitor_errors")}


# ---------------------------------------------------------------------- bags

def describe_bag(path, *, depth_topic=None, color_topic=None):
    """A bag (``.bag``, ``.db3``, ``.mcap``, a ROS2 bag folder), told apart by its topics as
    ``open_source`` tells it: a realsense-ros one as ``o3dtrack.io.rosbag.describe`` gives it,
    librealsense's own by :func:`describe_realsense_file`."""
    path = Path(path)
    if rosbag.bag_reader(path) == "ros":
        return rosbag.describe(path, depth_topic=depth_topic, color_topic=color_topic)
    return describe_realsense_file(path)


def describe_realsense_file(path):
    """A librealsense recording (``.bag`` ROS1, ``.db3`` ROS2), played through once by
    pyrealsense2 to count its frames: ``streams`` (``stream``, ``format``, ``width``,
    ``height``, ``fps`` each), ``frames`` (depth frames), ``width``, ``height`` and ``fps`` of
    the depth stream, ``duration_s`` (first to last depth frame), ``depth_scale``, the device's
    ``device_name`` and ``serial_number`` where recorded. Without pyrealsense2, a ``.bag`` is
    described from Open3D's reader's metadata (no frame count: ``frames`` is None)."""
    path = Path(path)
    container = "ROS1 .bag" if path.suffix.lower() == ".bag" else "ROS2 .db3"
    if importlib.util.find_spec("pyrealsense2") is None:
        if path.suffix.lower() == ".bag":
            return _describe_with_open3d(path, container)
        raise SourceError("reading .db3 files needs pyrealsense2: pip install 'o3dtrack[camera]'")
    import pyrealsense2 as rs

    try:
        device = rs.context().load_device(str(path))
    except RuntimeError as exc:
        raise SourceError(f"{path}: not a readable RealSense recording ({exc})") from None
    out = {"kind": "realsense file", "path": str(path), "container": container,
           "device_name": _info(rs, device, rs.camera_info.name),
           "serial_number": _info(rs, device, rs.camera_info.serial_number), "streams": [],
           "depth_scale": None}
    for sensor in device.query_sensors():
        if sensor.is_depth_sensor():
            units = sensor.as_depth_sensor().get_depth_scale()
            out["depth_scale"] = round(1.0 / units, 3) if units > 0 else None
        for profile in sensor.get_stream_profiles():
            if not profile.is_video_stream_profile():
                continue
            video = profile.as_video_stream_profile()
            out["streams"].append({"stream": profile.stream_name().lower(),
                                   "format": str(profile.format()).removeprefix("format."),
                                   "width": video.width(), "height": video.height(),
                                   "fps": profile.fps()})
    depth = next((s for s in out["streams"] if s["stream"] == "depth"), None)
    out.update(width=depth and depth["width"], height=depth and depth["height"],
               fps=depth and depth["fps"])
    frames, first, last = _count_depth_frames(rs, path) if depth else (0, None, None)
    out.update(frames=frames, duration_s=None if first is None else (last - first) / 1000.0)
    return out


def _info(rs, device, field):
    return device.get_info(field) if device.supports(field) else None


def _count_depth_frames(rs, path):
    """(depth frames, first and last timestamp in ms) of a recording, played as fast as it
    reads."""
    config = rs.config()
    config.enable_device_from_file(str(path), repeat_playback=False)
    pipeline = rs.pipeline()
    try:
        profile = pipeline.start(config)
    except RuntimeError as exc:
        raise SourceError(f"{path}: not a readable RealSense recording ({exc})") from None
    try:
        playback = profile.get_device().as_playback()
        # playing starts in real time, which may drop frames: rewind, then frame by frame
        playback.pause()
        playback.set_real_time(False)
        playback.seek(_zero_time())
        playback.resume()
        seen, first, last, silent_ms = set(), None, None, 0
        while silent_ms < _PLAYBACK_SILENCE_MS:
            ok, frames = pipeline.try_wait_for_frames(_PLAYBACK_POLL_MS)
            if not ok:
                if playback.current_status() == rs.playback_status.stopped:
                    break
                silent_ms += _PLAYBACK_POLL_MS
                continue
            silent_ms = 0
            depth = frames.get_depth_frame()
            if not depth or depth.get_frame_number() in seen:
                continue
            seen.add(depth.get_frame_number())
            stamp = depth.get_timestamp()
            first = stamp if first is None else min(first, stamp)
            last = stamp if last is None else max(last, stamp)
    finally:
        pipeline.stop()
    return len(seen), first, last


def _zero_time():
    import datetime

    return datetime.timedelta(0)


def _describe_with_open3d(path, container):
    import open3d as o3d

    reader = o3d.t.io.RSBagReader()
    if not reader.open(str(path)):
        raise SourceError(f"{path}: not a readable RealSense .bag file")
    meta = reader.metadata
    reader.close()
    fps = float(meta.fps) or None
    return {"kind": "realsense file", "path": str(path), "container": container,
            "device_name": meta.device_name or None, "serial_number": meta.serial_number or None,
            "streams": [{"stream": "depth", "format": str(meta.depth_format), "width": meta.width,
                         "height": meta.height, "fps": fps}],
            "depth_scale": float(meta.depth_scale), "width": meta.width, "height": meta.height,
            "fps": fps, "frames": None, "duration_s": meta.stream_length_usec * 1e-6}


# ---------------------------------------------------------------------- output

def json_ready(value):
    """``value`` with NaN and infinities as None (JSON has none) and tuples as lists."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    return value


def json_text(value):
    """``value`` as one line of strict JSON (NaN as null)."""
    return json.dumps(json_ready(value), allow_nan=False)


def _number(value, fmt, unit=""):
    return "?" if value is None else f"{value:{fmt}}{unit}"


def _triple(values, fmt=".2f"):
    # a value that rounds to zero reads as 0, whichever its sign
    return "?" if values is None else ", ".join(f"{v:{fmt}}".replace("-", "", 1)
                                                if float(f"{v:{fmt}}") == 0 else f"{v:{fmt}}"
                                                for v in values)


def text_lines(d):
    """A description (:func:`describe`) as lines to read."""
    render = {"frame folder": _recording_lines, "camera folder": _cameras_lines,
              "realsense file": _realsense_lines, "calibration": _calibration_lines,
              "model": _model_lines, "ros bag": _ros_lines}[d["kind"]]
    return render(d)


def _recording_lines(d):
    if "error" in d:
        return [f"{d['path']}: unreadable ({d['error']})"]
    lines = [f"{d['path']}: frame folder, {d['frames']} frames, {d['width']}x{d['height']}, "
             f"fx={d['fx']:.1f} fy={d['fy']:.1f} cx={d['cx']:.1f} cy={d['cy']:.1f}, "
             f"depth_scale={d['depth_scale']:g}"]
    if d["frames"] > 1:
        nominal = "" if d["fps_nominal"] is None else f"; intrinsic.json says {d['fps_nominal']:g}"
        lines.append(f"  frames {d['start_s']:.3f}..{d['end_s']:.3f} s ({d['duration_s']:.1f} s, "
                     f"{_number(d['fps'], '.2f')} FPS{nominal})")
    elif d["frames"]:
        lines.append(f"  one frame at {d['start_s']:.3f} s")
    if d["device_name"] or d["serial_number"]:
        lines.append(f"  camera: {d['device_name'] or '?'}, serial {d['serial_number'] or '?'}")
    log = d["robot_log"]
    if log is not None:
        lines.append(f"  robot log: {log['rows']} rows, {log['start_s']:.3f}..{log['end_s']:.3f} s "
                     f"({_number(log['rate_hz'], '.1f')} Hz); {log['frames_outside']} frames "
                     "outside its span")
    elif d["robot_log_error"] is not None:
        lines.append(f"  robot log: unusable ({d['robot_log_error']})")
    else:
        lines.append("  robot log: none")
    lines.append(f"  camera pose: {'yes' if d['camera_pose'] else 'no'}; "
                 f"masks: {'yes' if d['masks'] else 'no'}")
    return lines


def _cameras_lines(d):
    names = ", ".join(c["name"] for c in d["cameras"])
    lines = [f"{d['path']}: folder of {len(d['cameras'])} camera"
             f"{'s' if len(d['cameras']) != 1 else ''} ({names})"]
    for camera in d["cameras"]:
        lines += ["  " + line for line in _recording_lines(camera)]
    return lines


def _realsense_lines(d):
    frames = "? frames" if d["frames"] is None else f"{d['frames']} frames"
    lines = [f"{d['path']}: librealsense recording ({d['container']}), {frames}, "
             f"{d['width'] or '?'}x{d['height'] or '?'}, {_number(d['duration_s'], '.1f', ' s')}"]
    if d["device_name"] or d["serial_number"]:
        lines.append(f"  camera: {d['device_name'] or '?'}, serial {d['serial_number'] or '?'}")
    for s in d["streams"]:
        lines.append(f"  {s['stream']}: {s['width']}x{s['height']} {s['format']} at "
                     f"{_number(s['fps'], 'g')} FPS")
    if d["depth_scale"] is not None:
        lines.append(f"  depth_scale={d['depth_scale']:g}")
    lines.append("  robot log: none (a RealSense file holds the camera's streams only)")
    return lines


def _ros_lines(d):
    lines = [f"{d['path']}: {d.get('container', d['kind'])}, "
             f"{_number(d.get('frames'), 'd', ' frames')}, "
             f"{d.get('width') or '?'}x{d.get('height') or '?'} at "
             f"{_number(d.get('fps'), '.2f')} FPS, {_number(d.get('duration_s'), '.1f', ' s')}"]
    if d.get("problem"):
        lines.append(f"  not readable as a camera: {d['problem']}")
    else:
        lines.append(f"  depth: {d.get('depth_topic')}; colour: {d.get('color_topic') or 'none'}"
                     f" ({'one optical frame' if d.get('aligned') else d.get('registration')})")
    width = max((len(t["name"]) for t in d.get("topics", [])), default=0)
    for topic in d.get("topics", []):
        lines.append(f"  {topic['name']:<{width}}  {topic['type']}  {topic['count']} messages")
    return lines


def _calibration_lines(d):
    poses = d["reference_pose_deg"] or []
    x, y, z = d["translation_mm"]
    lines = [f"{d['path']}: calibration of camera {d['camera']}, residual "
             f"{d['residual_mm']:.2f} mm, {len(poses)} pose{'s' if len(poses) != 1 else ''} held"
             f"{', refined over a training run' if d['refined'] else ''}",
             f"  camera in the robot frame: x={x:.1f} y={y:.1f} z={z:.1f} mm",
             f"  rotation: quaternion (x, y, z, w) ({_triple(d['quaternion_xyzw'], '.6f')}); "
             f"roll, pitch, yaw {_triple(d['rpy_deg'])} deg"]
    if d["width"] is not None:
        lines.append(f"  camera: {d['width']}x{d['height']}, serial {d['serial_number'] or '?'}")
    background = d["background"]
    if background is None:
        lines.append("  background subtractor: none (calibrate --background fits one)")
    else:
        lines.append(f"  background subtractor: {background['file']} "
                     f"({'beside it' if background['found'] else 'missing'})")
    return lines


def _model_lines(d):
    lines = [f"{d['path']}: {d['model_kind']} model (format {d['format']}, made by o3dtrack "
             f"{d['o3dtrack_version'] or '?'})"
             f"{', fused: ' + str(len(d['members'])) + ' members' if d['members'] else ''}"]
    frames = "" if d["frames"] is None else f" ({d['frames']} frames)"
    lines.append(f"  trained on: {', '.join(d['recordings']) or '?'}{frames}")
    if d["calibrations"]:
        lines.append(f"  calibration: {', '.join(d['calibrations'])}")
    if d["training_error_deg"] is not None:
        raw = d["training_error_raw_deg"]
        raw = "" if raw is None else f" ({_triple(raw)} before the correction)"
        lines.append(f"  training error per angle: {_triple(d['training_error_deg'])} deg{raw}")
    if d["validation_error_deg"] is not None:
        epoch = "" if d["best_epoch"] is None else f" (best epoch {d['best_epoch']})"
        lines.append(f"  validation error per angle: {_triple(d['validation_error_deg'])} deg"
                     f"{epoch}")
    elif d["model_kind"] == "graph":
        lines.append("  validation error: none kept (a graph model keeps its training error)")
    learned = d["monitor_errors"]
    if isinstance(learned, dict):
        frames = "" if learned.get("frames") is None else f" ({learned['frames']} frames)"
        lines.append(f"  monitor's errors from: {', '.join(learned.get('recordings', []))}{frames}")
    return lines
