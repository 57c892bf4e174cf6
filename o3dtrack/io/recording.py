"""The recording folder (an Open3D frame folder): read it, write it, and interpolate the robot log
to frames. Each file's contents are on the docs' file formats page (``docs/formats.md``).

Layout (what ``o3d.t.io.RSBagReader.save_frames`` writes, plus two CSVs)::

    <recording>/intrinsic.json  color/00000.jpg  depth/00000.png  frames.csv
                robot_state.csv camera_pose.json masks/00000.png   (the last three optional)
"""

from __future__ import annotations

import csv
import json
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from o3dtrack.errors import RecordingError
from o3dtrack.io.png import decode_depth_png

FRAMES_COLUMNS = ("frame", "timestamp_s")
STATE_COLUMNS = ("timestamp_s", "alpha0_deg", "alpha1_deg", "alpha2_deg")
_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def evenly_spaced(n, count):
    """At most ``count`` distinct indices spread evenly over 0 .. n - 1 (all of them if fewer)."""
    return np.unique(np.linspace(0, n - 1, min(n, count)).round().astype(int))


def intrinsic_from_K(K, width, height, *, depth_scale=1000.0, fps=30.0, device_name="",
                     serial_number="", stream_length_usec=0):
    """The intrinsic.json dictionary, as Open3D's RGBDVideoMetadata writes it.

    Parameters
    ----------
    K : array_like, shape (3, 3), pixels
    width, height : int, pixels
    depth_scale : float
        Depth units per metre.
    """
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3):
        raise ValueError(f"Expected (3, 3) intrinsic matrix, got {K.shape}")
    return {
        "width": int(width),
        "height": int(height),
        "intrinsic_matrix": K.flatten(order="F").tolist(),
        "depth_scale": float(depth_scale),
        "fps": float(fps),
        "device_name": str(device_name),
        "serial_number": str(serial_number),
        "color_format": "RGB8",
        "depth_format": "Z16",
        "color_channels": 3,
        "stream_length_usec": int(stream_length_usec),
    }


def K_from_intrinsic(intrinsic):
    """The (3, 3) intrinsic matrix K of an intrinsic.json dictionary (stored column-major)."""
    values = np.asarray(intrinsic["intrinsic_matrix"], dtype=float)
    if values.shape != (9,):
        raise ValueError(f"Expected 9 intrinsic_matrix numbers, got {values.size}")
    return values.reshape(3, 3, order="F")


@dataclass
class Frame:
    """One RGB-D frame of a recording.

    Attributes
    ----------
    index : int
    timestamp : float, seconds
    color : ndarray, shape (h, w, 3), uint8 RGB, or None
        None where the frame was read for tracking only (``Recording.frame(color=False)``).
    depth : ndarray, shape (h, w), uint16, ``depth_scale`` units per metre
    K : ndarray, shape (3, 3), pixels
        The intrinsic matrix.
    depth_scale : float
    mask : ndarray, shape (h, w), uint8, or None
        Simulator ground truth: 255 moving arm, 128 static base, 0 elsewhere.
    grey : ndarray, shape (ceil(h / 2), ceil(w / 2)), uint8, or None
        The grey level at half size, decoded straight from the colour file where the frame was
        read without its colour (the background subtractor needs no more).
    arrived : float or None, seconds of ``time.monotonic()``
        When a live frame reached this host (a camera's queue may hold it a few frames before
        it is taken); None for a recording, which has no arrival of its own.
    """

    index: int
    timestamp: float
    color: np.ndarray | None
    depth: np.ndarray
    K: np.ndarray
    depth_scale: float
    mask: np.ndarray | None = None
    grey: np.ndarray | None = None
    arrived: float | None = None

    def grey_image(self, size):
        """The grey level (uint8) at ``size`` (width, height), area-averaged: from the half-size
        grey read with the frame where it has one (as it is, when that is the size asked for),
        else from the colour image."""
        size = tuple(int(v) for v in size)
        grey = self.grey if self.grey is not None else cv2.cvtColor(self.color, cv2.COLOR_RGB2GRAY)
        if grey.shape[::-1] == size:
            return grey
        return cv2.resize(grey, size, interpolation=cv2.INTER_AREA)

    @property
    def rgbd(self):
        """The frame as an ``open3d.t.geometry.RGBDImage``."""
        import open3d as o3d  # only here: the rest of the io layer does without Open3D

        return o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(np.ascontiguousarray(self.color)),
                                        o3d.t.geometry.Image(np.ascontiguousarray(self.depth)))


class Recording:
    """A recording folder, opened and checked.

    Parameters
    ----------
    path : str or Path

    Raises
    ------
    RecordingError
        Naming the file at fault: a missing folder, a malformed intrinsic.json, a CSV with missing
        columns, non-monotonic timestamps, or image counts that disagree.
    """

    def __init__(self, path):
        self.path = Path(path)
        if not self.path.is_dir():
            raise RecordingError(f"{self.path}: recording folder not found")
        self.intrinsic = self._read_intrinsic()
        self.width = int(self.intrinsic["width"])
        self.height = int(self.intrinsic["height"])
        self.K = K_from_intrinsic(self.intrinsic)
        self.depth_scale = float(self.intrinsic.get("depth_scale", 1000.0))
        self.fps = float(self.intrinsic.get("fps", 0.0))
        self.color_files = self._image_files("color")
        self.depth_files = self._image_files("depth")
        if len(self.color_files) != len(self.depth_files):
            self.color_files, self.depth_files = self._numbered_pairs()
        mask_dir = self.path / "masks"
        self.mask_files = self._image_files("masks") if mask_dir.is_dir() else None
        if self.mask_files is not None and len(self.mask_files) != len(self.depth_files):
            raise RecordingError(f"{mask_dir}: {len(self.mask_files)} masks for "
                                 f"{len(self.depth_files)} frames")
        self.timestamps = self._read_timestamps()
        # tracking needs no robot log: a bad one is raised where the log is used
        self.robot_log_error = None
        try:
            self.robot_state = self._read_robot_state()
        except RecordingError as exc:
            self.robot_state, self.robot_log_error = None, exc
        self.cam2robot = self._read_camera_pose()

    def __len__(self):
        return len(self.depth_files)

    def __iter__(self):
        return (self.frame(i) for i in range(len(self)))

    def __repr__(self):
        return f"Recording({str(self.path)!r}, frames={len(self)}, {self.width}x{self.height})"

    def summary(self):
        """What the recording holds, as plain values (JSON-able): ``frames``, ``width`` and
        ``height`` (pixels), ``fx fy cx cy`` (pixels), ``depth_scale``, ``device_name``,
        ``serial_number``, the frame times (``start_s``, ``end_s``, ``duration_s``, seconds),
        ``fps`` as the times give it and ``fps_nominal`` as intrinsic.json says (None where it
        says none), ``robot_log`` (``rows``, ``start_s``, ``end_s``, ``rate_hz`` and the
        ``frames_outside`` its span; None without a usable log, and then ``robot_log_error``
        says why where there is one), and whether it has ``camera_pose`` and ``masks``."""
        K, t = self.K, self.timestamps
        span = float(t[-1] - t[0]) if len(t) else 0.0
        out = {"frames": len(self), "width": self.width, "height": self.height,
               "fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]),
               "cy": float(K[1, 2]), "depth_scale": self.depth_scale,
               "device_name": str(self.intrinsic.get("device_name", "")),
               "serial_number": str(self.intrinsic.get("serial_number", "")),
               "start_s": float(t[0]) if len(t) else None,
               "end_s": float(t[-1]) if len(t) else None, "duration_s": span,
               "fps": (len(t) - 1) / span if span > 0 else None,
               "fps_nominal": self.fps if self.fps > 0 else None,
               "robot_log": None,
               "robot_log_error": None if self.robot_log_error is None else str(self.robot_log_error),
               "camera_pose": self.cam2robot is not None, "masks": self.mask_files is not None}
        if self.robot_state is not None:
            log_t = self.robot_state[0]
            log_span = float(log_t[-1] - log_t[0])
            _, inside = self.state_at()
            out["robot_log"] = {"rows": len(log_t), "start_s": float(log_t[0]),
                                "end_s": float(log_t[-1]),
                                "rate_hz": (len(log_t) - 1) / log_span if log_span > 0 else None,
                                "frames_outside": int((~inside).sum())}
        return out

    # ------------------------------------------------------------------ frames
    def frame(self, index, *, mask=True, color=True):
        """Read frame ``index`` as a :class:`Frame`, with its ground-truth mask where the
        recording has one and ``mask`` is True (tracking never needs it).

        With ``color`` False the colour image is not decoded: the frame carries its grey level
        at half size instead (``Frame.grey``), which the JPEG decoder gives straight from a
        quarter of the coefficients, in a third of the full decode's time. Tracking needs no
        more.

        Raises
        ------
        RecordingError
            If an image is unreadable or not of the recording's size.
        """
        if not 0 <= index < len(self):
            raise IndexError(f"frame {index} out of range 0..{len(self) - 1}")
        rgb = grey = truth = None
        if color:
            rgb = cv2.cvtColor(self._read_image(self.color_files[index], cv2.IMREAD_COLOR,
                                                np.uint8, 3), cv2.COLOR_BGR2RGB)
        else:
            grey = self._read_image(self.color_files[index], cv2.IMREAD_REDUCED_GRAYSCALE_2,
                                    np.uint8, None, reduced=2)
        depth = self._read_image(self.depth_files[index], cv2.IMREAD_UNCHANGED, np.uint16, None,
                                 decode=decode_depth_png)
        if mask and self.mask_files is not None:
            truth = self._read_image(self.mask_files[index], cv2.IMREAD_UNCHANGED, np.uint8, None)
        return Frame(index=index, timestamp=float(self.timestamps[index]), color=rgb,
                     depth=depth, K=self.K, depth_scale=self.depth_scale, mask=truth, grey=grey)

    def _read_image(self, path, flags, dtype, channels, reduced=1, decode=None):
        """An image file decoded by OpenCV with ``flags``, or first by ``decode(data)`` where that
        gives it (None: OpenCV's turn), checked against the recording's size and ``dtype``."""
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise RecordingError(f"{path}: missing") from None
        except OSError as exc:
            raise RecordingError(f"{path}: {exc.strerror or exc}") from None
        image = None if decode is None else decode(data)
        if image is None:
            image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
        if image is None:
            raise RecordingError(f"{path}: unreadable image")
        # a reduced decode rounds up (JPEG) or down (other formats)
        sizes = {(-(-self.height // reduced), -(-self.width // reduced)),
                 (self.height // reduced, self.width // reduced)}
        if image.shape[:2] not in sizes:
            got = f"{image.shape[1]}x{image.shape[0]}" + (f" at 1/{reduced} size" if reduced > 1 else "")
            raise RecordingError(f"{path}: image is {got}, "
                                 f"expected {self.width}x{self.height} (intrinsic.json)")
        if image.dtype != dtype or (channels is None and image.ndim != 2):
            raise RecordingError(f"{path}: expected a single-channel {np.dtype(dtype).name} image, "
                                 f"got {image.dtype.name} with shape {image.shape}")
        return image

    # ------------------------------------------------------------------ robot state
    def state_at(self, timestamps=None):
        """The robot log linearly interpolated to frame times.

        Parameters
        ----------
        timestamps : array_like, shape (n,), seconds, optional
            Defaults to the recording's frame timestamps.

        Returns
        -------
        angles : ndarray, shape (n, 3), degrees
            NaN where a time lies outside the log's span (never extrapolated), or in a gap of
            the log (:meth:`in_log_gaps`: a straight line across a gap is a guess).
        inside : ndarray, shape (n,), bool
            True where the time lies within the log's span and in no gap.

        Raises
        ------
        RecordingError
            If the recording has no robot_state.csv.
        """
        if self.robot_log_error is not None:
            raise self.robot_log_error
        if self.robot_state is None:
            raise RecordingError(f"{self.path / 'robot_state.csv'}: no robot log in this recording")
        t = self.timestamps if timestamps is None else np.asarray(timestamps, dtype=float)
        log_t, log_angles = self.robot_state
        inside = (t >= log_t[0]) & (t <= log_t[-1]) & ~self.in_log_gaps(t)
        angles = np.full((len(t), 3), np.nan)
        for j in range(3):
            angles[inside, j] = np.interp(t[inside], log_t, log_angles[:, j])
        return angles, inside

    def log_gap_s(self):
        """The longest time between two rows of the robot log that is interpolated across: five
        times the log's median interval (a log that stops for longer has lost rows)."""
        log_t = self.robot_state[0]
        return 5.0 * float(np.median(np.diff(log_t)))

    def in_log_gaps(self, timestamps=None):
        """True where a time (default: the frames') falls between two log rows further apart
        than :meth:`log_gap_s`; all False without a robot log."""
        t = self.timestamps if timestamps is None else np.asarray(timestamps, dtype=float)
        if self.robot_state is None:
            return np.zeros(len(t), bool)
        log_t = self.robot_state[0]
        after = np.clip(np.searchsorted(log_t, t, side="right"), 1, len(log_t) - 1)
        gap = log_t[after] - log_t[after - 1]
        return (t > log_t[0]) & (t < log_t[-1]) & (gap > self.log_gap_s())

    # ------------------------------------------------------------------ file parsing
    def _read_intrinsic(self):
        path = self.path / "intrinsic.json"
        try:
            intrinsic = json.loads(path.read_text())
        except FileNotFoundError:
            raise RecordingError(f"{path}: missing") from None
        except (OSError, ValueError) as exc:
            raise RecordingError(f"{path}: not valid JSON ({exc})") from None
        missing = [k for k in ("width", "height", "intrinsic_matrix") if k not in intrinsic]
        if missing:
            raise RecordingError(f"{path}: missing keys {', '.join(missing)}")
        try:
            K = K_from_intrinsic(intrinsic)
            width, height = int(intrinsic["width"]), int(intrinsic["height"])
            depth_scale = float(intrinsic.get("depth_scale", 1000.0))
        except (TypeError, ValueError) as exc:
            raise RecordingError(f"{path}: {exc}") from None
        if width <= 0 or height <= 0:
            raise RecordingError(f"{path}: image size {width}x{height}")
        if not (np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0):
            raise RecordingError(f"{path}: focal lengths fx={K[0, 0]:g}, fy={K[1, 1]:g} (they must "
                                 "be positive pixels)")
        if not (np.isfinite(depth_scale) and depth_scale > 0):
            raise RecordingError(f"{path}: depth_scale {depth_scale:g} (units per metre, positive)")
        return intrinsic

    def _numbered_pairs(self):
        """Colour and depth files by frame number where a folder lacks some: a missing file
        (named as its neighbours are) is then that frame's read error, not the recording's. Only
        files named by their frame number (00012.png), counting from 0, can be paired so; others
        are refused."""
        def numbered(files):
            stems = [p.stem for p in files]
            if not all(s.isdigit() for s in stems):
                return None
            return {int(s): p for s, p in zip(stems, files)}

        color, depth = numbered(self.color_files), numbered(self.depth_files)
        if not color or not depth:
            raise RecordingError(f"{self.path}: {len(self.color_files)} colour images but "
                                 f"{len(self.depth_files)} depth images")
        count = max([*color, *depth]) + 1
        frames = self.path / "frames.csv"
        if frames.exists():
            count = max(count, len(_read_csv(frames, FRAMES_COLUMNS)))

        def named(files, folder):
            # a missing frame's file is named as its neighbours are, so its error names it
            first = next(iter(files.values()))
            width, suffix = len(first.stem), first.suffix
            return [files.get(i, self.path / folder / f"{i:0{width}d}{suffix}")
                    for i in range(count)]

        return named(color, "color"), named(depth, "depth")

    def _image_files(self, folder):
        directory = self.path / folder
        if not directory.is_dir():
            raise RecordingError(f"{directory}: folder missing")
        return sorted(p for p in directory.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES)

    def _read_timestamps(self):
        path = self.path / "frames.csv"
        if not path.exists():
            if self.fps <= 0:
                raise RecordingError(f"{path}: missing, and intrinsic.json has no fps to derive "
                                     "timestamps from")
            return np.arange(len(self)) / self.fps
        rows = _read_csv(path, FRAMES_COLUMNS)
        if len(rows) != len(self):
            raise RecordingError(f"{path}: {len(rows)} rows for {len(self)} frames")
        if not np.array_equal(rows[:, 0], np.arange(len(rows))):
            raise RecordingError(f"{path}: frame column must count 0, 1, 2, ...")
        _check_monotonic(path, rows[:, 1])
        return rows[:, 1]

    def _read_robot_state(self):
        path = self.path / "robot_state.csv"
        return read_robot_log(path) if path.exists() else None

    def _read_camera_pose(self):
        path = self.path / "camera_pose.json"
        if not path.exists():
            return None
        try:
            T = np.asarray(json.loads(path.read_text())["cam2robot"], dtype=float)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise RecordingError(f"{path}: cannot read cam2robot ({exc})") from None
        if T.shape != (4, 4):
            raise RecordingError(f"{path}: expected (4, 4) cam2robot, got {T.shape}")
        return T


#: Depths a D435 measures, metres (it reads nothing nearer than about 0.1 m, and its error grows
#: with the square of the distance past a few metres).
SENSOR_RANGE_M = (0.1, 10.0)


def check_depth_scale(frame, where):
    """Raise RecordingError where a frame's depth cannot be in metres at its ``depth_scale``: the
    median valid depth a factor of ten or more outside :data:`SENSOR_RANGE_M` (a recording
    written in millimetres with depth_scale 1, or in metres as uint16). ``where`` names the
    source in the message."""
    valid = frame.depth[frame.depth > 0]
    if not len(valid):
        return
    median = float(np.median(valid)) / frame.depth_scale
    near, far = SENSOR_RANGE_M
    if near / 10 <= median <= far * 10:
        return
    exponent = max(3, 3 * abs(round(np.log10(median) / 3)))  # from 1 m, in steps of 1000
    which = "large" if median < near else "small"
    raise RecordingError(
        f"{where}: frame {frame.index}'s median depth is {median:.4g} m at depth_scale "
        f"{frame.depth_scale:g}, but a depth camera sees {near:g}-{far:g} m: depth_scale looks "
        f"{10 ** exponent:g} times too {which} (or the depth was stored in other units)")


def read_robot_log(path):
    """A recording's robot_state.csv: times (n,), seconds, increasing, and angles (n, 3), degrees."""
    rows = _read_csv(path, STATE_COLUMNS)
    if len(rows) < 2:
        raise RecordingError(f"{path}: needs at least two rows to interpolate")
    _check_monotonic(path, rows[:, 0])
    return rows[:, 0], rows[:, 1:]


def _read_csv(path, columns):
    """Rows of a numeric CSV with a header, as a float array of the named columns, in order."""
    try:
        with open(path, newline="") as f:
            reader = csv.reader(f)
            header = [h.strip() for h in next(reader, [])]
            missing = [c for c in columns if c not in header]
            if missing:
                raise RecordingError(f"{path}: missing columns {', '.join(missing)} "
                                     f"(expected {','.join(columns)})")
            index = [header.index(c) for c in columns]
            rows = []
            for line_no, row in enumerate(reader, start=2):
                if not row:
                    continue
                try:
                    rows.append([float(row[i]) for i in index])
                except (IndexError, ValueError):
                    raise RecordingError(f"{path}: line {line_no} is malformed: {','.join(row)}") \
                        from None
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read ({exc})") from None
    return np.asarray(rows, dtype=float).reshape(-1, len(columns))


def _check_monotonic(path, t):
    if not np.all(np.isfinite(t)):
        raise RecordingError(f"{path}: timestamps must be finite")
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        raise RecordingError(f"{path}: timestamps not increasing at row {bad[0] + 1} "
                             f"({t[bad[0]]:.6f} then {t[bad[0] + 1]:.6f})")


class RecordingWriter:
    """Write a recording folder frame by frame; every row is flushed as it is written.

    Parameters
    ----------
    path : str or Path
        A folder that does not exist or is empty.
    K : array_like, shape (3, 3), pixels
        The intrinsic matrix.
    width, height : int
    depth_scale : float
        Depth units per metre.
    fps : float
    device_name, serial_number : str
    color_format : {".jpg", ".png"}
    background : bool
        Encode and write images on a worker thread (OpenCV releases the GIL while encoding), so
        the caller can make the next frame meanwhile. Rows still land in order, each after its
        images; an error surfaces at the next call or at :meth:`close`.
    """

    _MAX_PENDING = 8

    def __init__(self, path, K, width, height, *, depth_scale=1000.0, fps=30.0,
                 device_name="", serial_number="", color_format=".jpg", background=False):
        self.path = Path(path)
        if self.path.exists() and any(self.path.iterdir()):
            raise RecordingError(f"{self.path}: output folder exists and is not empty")
        if color_format not in (".jpg", ".png"):
            raise ValueError(f"Expected color_format .jpg or .png, got {color_format!r}")
        self.width, self.height = int(width), int(height)
        self.color_format = color_format
        self.intrinsic = intrinsic_from_K(K, width, height, depth_scale=depth_scale, fps=fps,
                                          device_name=device_name, serial_number=serial_number)
        for folder in ("color", "depth"):
            (self.path / folder).mkdir(parents=True, exist_ok=True)
        self._write_intrinsic()
        self._frames_file = open(self.path / "frames.csv", "w", newline="")
        self._frames_file.write(",".join(FRAMES_COLUMNS) + "\n")
        self._frames_file.flush()
        self._state_file = None
        self._executor = ThreadPoolExecutor(max_workers=1) if background else None
        self._pending = deque()
        self.count = 0
        self._last_timestamp = -np.inf
        self._first_timestamp = None

    def _write_intrinsic(self):
        (self.path / "intrinsic.json").write_text(json.dumps(self.intrinsic, indent=4) + "\n")

    def write_frame(self, color, depth, timestamp, mask=None):
        """Append one frame.

        Parameters
        ----------
        color : ndarray, shape (h, w, 3), uint8 RGB
        depth : ndarray, shape (h, w), uint16
        timestamp : float, seconds, greater than the previous frame's
        mask : ndarray, shape (h, w), uint8, optional
        """
        shape = (self.height, self.width)
        if color.shape != shape + (3,) or color.dtype != np.uint8:
            raise ValueError(f"Expected colour of shape {shape + (3,)} uint8, got {color.shape} "
                             f"{color.dtype}")
        if depth.shape != shape or depth.dtype != np.uint16:
            raise ValueError(f"Expected depth of shape {shape} uint16, got {depth.shape} {depth.dtype}")
        if timestamp <= self._last_timestamp:
            raise ValueError(f"timestamps must increase: {timestamp} after {self._last_timestamp}")
        if mask is not None and (mask.shape != shape or mask.dtype != np.uint8):
            raise ValueError(f"Expected mask of shape {shape} uint8, got {mask.shape} {mask.dtype}")
        job = (self.count, color, depth, mask, timestamp)
        if self._executor is None:
            self._write(*job)
        else:
            while len(self._pending) >= self._MAX_PENDING or \
                    (self._pending and self._pending[0].done()):
                self._pending.popleft().result()
            self._pending.append(self._executor.submit(self._write, *job))
        if self._first_timestamp is None:
            self._first_timestamp = timestamp
        self._last_timestamp = timestamp
        self.count += 1

    def _write(self, index, color, depth, mask, timestamp):
        name = f"{index:05d}"
        _write_image(self.path / "color" / (name + self.color_format),
                     cv2.cvtColor(color, cv2.COLOR_RGB2BGR))
        _write_image(self.path / "depth" / (name + ".png"), depth)
        if mask is not None:
            (self.path / "masks").mkdir(exist_ok=True)
            _write_image(self.path / "masks" / (name + ".png"), mask)
        self._frames_file.write(f"{index},{timestamp:.6f}\n")
        self._frames_file.flush()

    def write_state(self, timestamp, angles_deg):
        """Append one robot log row: a time in seconds and (alpha0, alpha1, alpha2) in degrees."""
        if self._state_file is None:
            self._state_file = open(self.path / "robot_state.csv", "w", newline="")
            self._state_file.write(",".join(STATE_COLUMNS) + "\n")
        a = np.asarray(angles_deg, dtype=float)
        self._state_file.write(f"{timestamp:.6f},{a[0]:.4f},{a[1]:.4f},{a[2]:.4f}\n")
        self._state_file.flush()

    def write_camera_pose(self, cam2robot):
        """Write camera_pose.json: the (4, 4) cam2robot transform, metres."""
        T = np.asarray(cam2robot, dtype=float)
        if T.shape != (4, 4):
            raise ValueError(f"Expected (4, 4) transform, got {T.shape}")
        (self.path / "camera_pose.json").write_text(json.dumps({"cam2robot": T.tolist()}, indent=4)
                                                    + "\n")

    def close(self):
        """Finish pending writes, close the CSVs and record the stream length in intrinsic.json."""
        try:
            while self._pending:
                self._pending.popleft().result()
        finally:
            if self._executor is not None:
                self._executor.shutdown(wait=True)
            self._finish()

    def _finish(self):
        if self._first_timestamp is not None:
            span = self._last_timestamp - self._first_timestamp
            self.intrinsic["stream_length_usec"] = int(round(span * 1e6))
            self._write_intrinsic()
        self._frames_file.close()
        if self._state_file is not None:
            self._state_file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _write_image(path, image):
    if not cv2.imwrite(str(path), image):
        raise RecordingError(f"{path}: cannot write image")
