"""Any source into a frame folder, and a frame folder into a ROS bag (``o3dtrack convert``).

A frame folder is written frame by frame (``RecordingWriter`` flushes each row), so a
conversion stopped part way leaves a folder that reads, with the frames it got to. A bag is
closed (its index written) with the frames it got to as well (``write_ros_bag``).
"""

from __future__ import annotations

import itertools
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np

from o3dtrack.errors import RecordingError, SourceError
from o3dtrack.io.recording import RecordingWriter, read_robot_log
from o3dtrack.io.rosbag import write_ros_bag
from o3dtrack.io.stream import BadFrame

#: The bag formats ``convert`` writes, by the output's suffix.
BAG_SUFFIXES = {".bag": "ros1", ".db3": "ros2", ".mcap": "mcap"}


def output_kind(path):
    """``"folder"`` or the bag format that ``convert`` writes to ``path``, by its suffix."""
    return BAG_SUFFIXES.get(Path(path).suffix.lower(), "folder")


def _frames(source, seconds, skipped):
    """The source's frames up to ``seconds`` after the first; bad frames, and frames whose time
    does not follow the one before (a bag's repeated header stamp), counted, not given."""
    first = last = None
    for frame in source:
        if isinstance(frame, BadFrame):
            skipped.append(frame)
            continue
        if last is not None and not frame.timestamp > last:
            skipped.append(BadFrame(frame.index, frame.timestamp,
                                    f"its time {frame.timestamp:.6f} s does not follow "
                                    f"{last:.6f} s"))
            continue
        if first is None:
            first = frame.timestamp
        if seconds is not None and frame.timestamp - first > seconds:
            return
        last = frame.timestamp
        yield frame


def convert(source, out, *, robot_log=None, seconds=None, color_format=".png", progress=None):
    """Write ``source``'s frames to ``out``: a frame folder, or a ROS bag (``.bag``, ``.db3``,
    ``.mcap``: realsense-ros's layout, ``o3dtrack.io.rosbag.write_ros_bag``).

    Parameters
    ----------
    source : o3dtrack.io.stream.Source
        Opened; for a frame folder, one that decodes its colour.
    out : str or Path
        A folder that does not exist or is empty, or a bag that does not exist.
    robot_log : str or Path, optional
        A robot_state.csv to attach to the frame folder (the source's own, for a frame folder,
        is carried over without it).
    seconds : float, optional
        Stop this long after the first frame (a live camera has no end).
    color_format : {".png", ".jpg"}
        The frame folder's colour images: PNG keeps the colour as it came.
    progress : callable, optional
        Called with each frame written.

    Returns
    -------
    dict
        ``frames`` written, ``skipped`` (frames that could not be read, or out of time order),
        ``ended`` (why the source stopped early, or None), ``robot_log`` (the log written, or
        None) and ``frames_outside_log`` (frames outside the log's span, or None).
    """
    out = Path(out)
    log = None
    if robot_log is not None:
        log = Path(robot_log)
        read_robot_log(log)  # refused before anything is written
    elif getattr(source, "recording", None) is not None:
        own = source.recording.path / "robot_state.csv"
        log = own if own.is_file() else None
    skipped = []
    frames = _frames(source, seconds, skipped)
    kind = output_kind(out)
    if kind == "folder":
        written = _to_folder(frames, out, log, color_format, _fps(source), progress)
    else:
        if robot_log is not None:
            raise SourceError(f"{out}: a robot log goes into a frame folder, not a bag")
        log = None
        written = write_ros_bag(out, frames, fmt=kind, progress=progress)
    if written == 0:
        raise SourceError(f"{source.name}: no frame to convert"
                          + (f" ({source.ended})" if source.ended else ""))
    done = {"frames": written, "skipped": len(skipped), "ended": source.ended,
            "robot_log": None, "frames_outside_log": None}
    if log is not None and kind == "folder":
        from o3dtrack.io.recording import Recording

        _, inside = Recording(out).state_at()
        done.update(robot_log=str(out / "robot_state.csv"),
                    frames_outside_log=int((~inside).sum()))
    return done


def _to_folder(frames, out, log, color_format, fps, progress):
    frames = iter(frames)
    first = next(frames, None)
    if first is None:
        return 0
    height, width = first.depth.shape
    writer = RecordingWriter(out, first.K, width, height, depth_scale=first.depth_scale,
                             fps=fps, color_format=color_format, background=True)
    with writer:
        for frame in itertools.chain([first], frames):
            if frame.depth.shape != (height, width):
                raise RecordingError(f"frame {frame.index}: depth is {frame.depth.shape[1]}x"
                                     f"{frame.depth.shape[0]}, the first was {width}x{height}")
            writer.write_frame(_rgb(frame), frame.depth, frame.timestamp)
            if progress is not None:
                progress(frame)
    if log is not None and log.resolve() != (out / "robot_state.csv").resolve():
        shutil.copyfile(log, out / "robot_state.csv")
    return writer.count


def _fps(source):
    """The source's frame rate where it knows one (the intrinsics' ``fps`` field), else 30."""
    recording = getattr(source, "recording", None)
    fps = recording.fps if recording is not None else getattr(source, "fps", None)
    return float(fps) if fps else 30.0


def _rgb(frame):
    if frame.color is not None and frame.color.shape[:2] == frame.depth.shape:
        return np.ascontiguousarray(frame.color, np.uint8)
    if frame.color is not None:
        return cv2.resize(frame.color, frame.depth.shape[::-1], interpolation=cv2.INTER_AREA)
    return np.zeros(frame.depth.shape + (3,), np.uint8)


def as_recording(spec, scratch, *, depth_topic=None, color_topic=None, robot_log=None,
                 progress=None):
    """A :class:`~o3dtrack.io.recording.Recording` of ``spec``: a frame folder as it is, any
    other source (a bag) converted into a new folder under ``scratch`` first, with
    ``robot_log`` attached, for the commands that read a recording's frames in any order
    (``calibrate``)."""
    from o3dtrack.io.recording import Recording
    from o3dtrack.io.sources import open_source

    path = Path(spec)
    folder = path.is_dir() and (path / "intrinsic.json").is_file()
    if folder and robot_log is not None:
        raise SourceError(f"{path}: a frame folder has its own robot_state.csv; --robot-log is "
                          "for a bag")
    if folder:
        return Recording(path)
    source = open_source(spec, depth_topic=depth_topic, color_topic=color_topic)
    out = Path(tempfile.mkdtemp(prefix=f"{path.stem or 'source'}-", dir=scratch))
    with source:
        convert(source, out, robot_log=robot_log, color_format=".png", progress=progress)
    return Recording(out)
