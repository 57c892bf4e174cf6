"""Frame sources behind one interface: a frame folder, a ROS1 .bag, a ROS2 .db3, a live RealSense.

:func:`open_source` picks the source from its argument. Iterating a source yields
:class:`~o3dtrack.io.recording.Frame` objects, or :class:`BadFrame` for a frame that could not be
read (the stream goes on). A file that ends early (truncated, corrupt) ends the stream; the reason
is left in ``source.ended``. Colour comes aligned to depth.
"""

from __future__ import annotations

import datetime
from pathlib import Path

import cv2
import numpy as np

from o3dtrack.errors import RecordingError, SourceError
from o3dtrack.io.recording import Frame, Recording
from o3dtrack.io.rosbag import RosBagSource, bag_format, bag_reader
from o3dtrack.io.stream import BadFrame, Source

__all__ = ["BadFrame", "Source", "FolderSource", "PacedSource", "LoopSource", "BagSource",
           "PlaybackSource", "RealSenseSource", "open_source", "write_db3", "read_ahead"]


class FolderSource(Source):
    """An Open3D frame folder (o3dtrack's recording format).

    Parameters
    ----------
    path : str or Path
    read_ahead : int
        Frames decoded ahead on a reader thread (0: read on the caller's thread). The image
        decoders release the GIL, so on a second core reading overlaps the tracking.
    color : bool
        Decode the colour images too (tracking needs only the grey level the frame gets
        without them).
    """

    def __init__(self, path, *, read_ahead=8, color=False):
        super().__init__(str(path))
        self.recording = Recording(path)
        self.color = color
        self.length = len(self.recording)
        self.read_ahead = read_ahead
        self.start = 0

    def start_at(self, index):
        """Begin the stream at frame ``index`` (a resumed run): the frames before are not read."""
        self.start = int(index)

    def __iter__(self):
        frames = self._frames()
        return read_ahead(frames, self.read_ahead) if self.read_ahead > 0 else frames

    def _frames(self):
        rec = self.recording
        for i in range(self.start, len(rec)):
            try:
                yield rec.frame(i, mask=False, color=self.color)
            except RecordingError as exc:
                yield BadFrame(i, float(rec.timestamps[i]), str(exc))


class _Raised:
    def __init__(self, exc):
        self.exc = exc


_END = object()


def read_ahead(items, depth):
    """Iterate ``items`` (a generator) on a reader thread, at most ``depth`` items ahead, in
    order. An exception in the reader is raised here, where the item it stopped at would have
    come. Stopping early (``close``, ``break``) stops the reader at its next item."""
    import queue
    import threading

    buffer = queue.Queue(maxsize=depth)
    stopped = threading.Event()

    def put(item):
        while not stopped.is_set():
            try:
                buffer.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def read():
        try:
            for item in items:
                if not put(item):
                    return
        except BaseException as exc:  # noqa: B036 - handed to the consumer, raised there
            put(_Raised(exc))
        finally:
            items.close()
            put(_END)

    reader = threading.Thread(target=read, name="o3dtrack-reader", daemon=True)
    reader.start()
    try:
        while True:
            item = buffer.get()
            if item is _END:
                return
            if isinstance(item, _Raised):
                raise item.exc
            yield item
    finally:
        stopped.set()
        reader.join(timeout=1.0)


#: Frames a live camera holds for the tracker (``rs.frame_queue``): a fit that takes longer than
#: a frame interval (a restart from the coarse search) then delays the next frames instead of
#: dropping them, and the tracker catches up while its fits are quicker than the interval. At
#: 90 FPS four frames bound the wait at 44 ms; with one, the newest frame replaces a waiting one,
#: as the SDK's own pipeline queue does.
LIVE_QUEUE = 4


class PacedSource(Source):
    """Frames delivered at a camera's pace, through a camera's frame queue: a benchmark's
    stand-in for a D435 at up to 90 FPS.

    A clock thread offers frame k at ``start + k / fps`` into a queue of ``queue`` frames. The
    consumer takes the oldest frame waiting; a frame offered to a full queue pushes out the
    oldest, which is dropped, as the SDK's ``frame_queue`` drops it. The frames play forward
    then backward (the motion stays continuous) for ``seconds``.

    Parameters
    ----------
    frames : list of Frame
        Decoded frames, colour included, as a camera gives them.
    fps : float
    seconds : float
    queue : int
        Frames the queue holds (:data:`LIVE_QUEUE` for a live camera; 1: only the newest).

    Attributes
    ----------
    offered, dropped : int
        Frames the clock offered, and those pushed out before they were taken.
    clock_late_s : float
        The most the clock thread itself woke after a frame was due. Past a frame interval the
        host stalled everything (a VM's stolen time), the clock then offers the missed frames at
        once, and those it pushes out are counted in ``dropped_late`` too.
    dropped_late : int
    busy_s : list of float
        For each frame taken, the seconds from its offer until the consumer came back for the
        next: its wait in the queue, plus the time the tracker spent on it.
    """

    live = True

    def __init__(self, frames, fps, seconds, *, queue=1):
        super().__init__(f"paced:{fps:g}fps")
        if not frames:
            raise SourceError("a paced source needs at least one frame")
        if queue < 1:
            raise SourceError(f"a frame queue holds at least one frame (got {queue})")
        self.frames, self.fps, self.seconds = list(frames), float(fps), float(seconds)
        self.queue = int(queue)
        self.length = int(self.fps * self.seconds)
        self.offered = self.dropped = self.dropped_late = 0
        self.clock_late_s = 0.0
        self.busy_s = []

    def _frame(self, k):
        return bounced(self.frames, k)

    def __iter__(self):
        import collections
        import threading
        import time

        waiting, ready, done = collections.deque(), threading.Condition(), threading.Event()
        start = time.monotonic() + 0.05

        def clock():
            for k in range(self.length):
                due = start + k / self.fps
                delay = due - time.monotonic()
                if delay > 0 and done.wait(delay):
                    return
                late = time.monotonic() - due
                self.clock_late_s = max(self.clock_late_s, late)
                with ready:
                    if len(waiting) == self.queue:
                        waiting.popleft()
                        self.dropped += 1
                        self.dropped_late += late > 1 / self.fps
                    waiting.append((k, due))
                    self.offered += 1
                    ready.notify()
            with ready:
                done.set()
                ready.notify()

        thread = threading.Thread(target=clock, name="o3dtrack-paced", daemon=True)
        thread.start()
        try:
            while True:
                with ready:
                    while not waiting and not done.is_set():
                        ready.wait()
                    if not waiting:
                        return
                    k, offered_at = waiting.popleft()
                frame = self._frame(k)
                yield Frame(k, offered_at - start, frame.color, frame.depth, frame.K,
                            frame.depth_scale, arrived=offered_at)
                self.busy_s.append(time.monotonic() - offered_at)
        finally:
            done.set()
            thread.join(timeout=1.0)


def bounced(frames, k):
    """The k-th frame of ``frames`` played forward, then backward, over and over (the motion
    stays continuous at the turns)."""
    n = len(frames)
    cycle = max(2 * n - 2, 1)
    i = k % cycle
    return frames[i if i < n else cycle - i]


class LoopSource(Source):
    """A recording's frames played forward and backward, over and over, for ``count`` frames as
    fast as they are taken: a stream as long as asked, for soak runs. Each frame gets its own
    index and a time at ``fps``.

    Parameters
    ----------
    frames : list of Frame
    count : int
    fps : float
    """

    live = True  # a stream without an end of its own, filtered online

    def __init__(self, frames, count, fps=30.0):
        super().__init__(f"loop:{count}")
        if not frames:
            raise SourceError("a looped source needs at least one frame")
        self.frames, self.length, self.fps = list(frames), int(count), float(fps)

    def __iter__(self):
        for k in range(self.length):
            frame = bounced(self.frames, k)
            yield Frame(k, k / self.fps, frame.color, frame.depth, frame.K, frame.depth_scale,
                        grey=frame.grey)


class BagSource(Source):
    """A ROS1 .bag recorded by a RealSense, read with ``open3d.t.io.RSBagReader``: the reader
    used where pyrealsense2 is not installed. It aligns depth to colour (the frames get the
    colour camera's size and intrinsics) and reads only RGB8/BGR8 colour with Z16 depth at one
    frame rate; a bag it cannot pair yields nothing, which is said."""

    def __init__(self, path):
        import open3d as o3d

        super().__init__(str(path))
        if not Path(path).is_file():
            raise SourceError(f"{path}: file not found")
        self._reader = o3d.t.io.RSBagReader()
        if not self._reader.open(str(path)):
            raise SourceError(f"{path}: not a readable RealSense .bag file")
        meta = self._reader.metadata
        self._K = np.asarray(meta.intrinsics.intrinsic_matrix, dtype=float)
        self._depth_scale = float(meta.depth_scale)
        fps = float(meta.fps) or 30.0
        self.length = int(round(meta.stream_length_usec * 1e-6 * fps)) or None

    def __iter__(self):
        i = 0
        while True:
            try:
                if self._reader.is_eof():
                    if i == 0:
                        self.ended = (f"{self.name}: Open3D's bag reader found no colour and depth "
                                      "frame pair in it (it needs RGB8/BGR8 colour and Z16 depth "
                                      "at one frame rate); pyrealsense2 reads more bags: pip "
                                      "install 'o3dtrack[camera]'")
                    return
                image = self._reader.next_frame()
                stamp = self._reader.get_timestamp() * 1e-6
            except RuntimeError as exc:
                self.ended = f"{self.name}: the file ends early ({exc})"
                return
            depth = np.asarray(image.depth)
            if depth.size == 0:
                if self._reader.is_eof():
                    return
                yield BadFrame(i, float("nan"), "empty frame")
            else:
                yield Frame(i, float(stamp), np.asarray(image.color)[..., :3].copy(),
                            depth.reshape(depth.shape[:2]).astype(np.uint16), self._K,
                            self._depth_scale)
            i += 1

    def close(self):
        self._reader.close()


class _PipelineSource(Source):
    """Frames from a pyrealsense2 pipeline (a played-back file or a camera), colour aligned to depth."""

    timeout_ms = 2000
    _refused = "cannot start"
    #: A live camera silent this long gets a ``no_frame`` row, and the stream waits on.
    silence_ms = 1000

    def _connected(self):
        """Whether the camera is still attached (a file always is)."""
        return True

    #: The frame queue the pipeline delivers into (:meth:`_start`), or None: the pipeline's own.
    _queue = None

    def _start(self, config, queue=None):
        """Start the pipeline on ``config``; with ``queue``, into a frame queue of that many
        framesets (``rs.frame_queue``, keeping its frames so the SDK's pool can refill), where
        the pipeline's own holds one."""
        rs = self._rs
        self._pipeline = rs.pipeline()
        try:
            if queue is None:
                profile = self._pipeline.start(config)
            else:
                self._queue = rs.frame_queue(int(queue), keep_frames=True)
                profile = self._pipeline.start(config, self._queue)
        except RuntimeError as exc:
            raise SourceError(f"{self.name}: {self._refused} ({exc})") from None
        self._profile = profile
        streams = [s.as_video_stream_profile() for s in profile.get_streams()
                   if s.is_video_stream_profile()]
        depth = [s for s in streams if s.stream_type() == rs.stream.depth]
        if not depth or depth[0].format() != rs.format.z16:
            self.close()
            held = ", ".join(_describe(s) for s in streams) or "no image stream"
            raise SourceError(f"{self.name}: holds no Z16 depth stream ({held}); o3dtrack "
                              "tracks from depth")
        depth = depth[0]
        k = depth.get_intrinsics()
        self._K = np.array([[k.fx, 0, k.ppx], [0, k.fy, k.ppy], [0, 0, 1]], dtype=float)
        scale = 1.0 / profile.get_device().first_depth_sensor().get_depth_scale()
        # the SDK stores the depth unit as float32: 1 mm comes back as 999.99995 per metre
        self._depth_scale = float(round(scale)) if abs(scale - round(scale)) < 1e-4 * scale else scale
        color = [s for s in streams if s.stream_type() == rs.stream.color]
        self._has_color = bool(color)
        if color and _format_name(color[0].format()) not in _COLOUR_TO_RGB:
            self.close()
            raise SourceError(f"{self.name}: colour in {_format_name(color[0].format())} cannot "
                              f"be read (read: {', '.join(sorted(_COLOUR_TO_RGB))})")
        # colour is reprojected onto depth unless it already is (same size and intrinsics)
        self._align = None
        if color:
            c = color[0].as_video_stream_profile().get_intrinsics()
            same = (c.width, c.height, c.fx, c.fy, c.ppx, c.ppy) == (k.width, k.height, k.fx, k.fy,
                                                                     k.ppx, k.ppy)
            self._align = None if same else rs.align(rs.stream.depth)

    def _frames(self, stop, *, rewound=False):
        """The stream's frames; with ``rewound`` (a playback sent back to its start after it
        began), a frameset whose timestamp does not pass the last one was read before the
        rewind and is skipped."""
        import time

        i, last, heard, last_color = 0, -np.inf, time.monotonic(), None
        wait = self.silence_ms if self.live else self.timeout_ms
        while True:
            try:
                ok, frames, arrived = self._next(wait)
            except RuntimeError as exc:
                self.ended = f"{self.name}: stream ended ({exc})"
                return
            if not ok and self.live and not stop():
                # a camera that stalls may come back; one that is unplugged will not
                if not self._connected():
                    self.ended = f"{self.name}: camera disconnected"
                    return
                silent = time.monotonic() - heard
                stamp = last + silent if np.isfinite(last) else float("nan")
                yield BadFrame(i, stamp, f"no frame for {silent:.1f} s", status="no_frame")
                i += 1
                continue
            if not ok:
                if not stop():
                    self.ended = f"{self.name}: no frame for {self.timeout_ms / 1000:g} s"
                return
            heard = time.monotonic()
            try:
                frames = self._align.process(frames) if self._align is not None else frames
                depth = frames.get_depth_frame()
                color = frames.get_color_frame() if self._has_color else None
                depth_image = np.asanyarray(depth.get_data()).copy()
                if color:
                    color_image = _rgb(np.asanyarray(color.get_data()),
                                       _format_name(color.get_profile().format()))
                    last_color = color_image
                elif last_color is not None:
                    # depth faster than colour (90 against 60 FPS): the last colour stands in,
                    # the background barely changes in a frame
                    color_image = last_color
                else:
                    color_image = np.zeros(depth_image.shape + (3,), np.uint8)
                stamp = frames.get_timestamp() / 1000.0
            except RuntimeError as exc:
                yield BadFrame(i, float("nan"), f"unreadable frame ({exc})")
            else:
                if rewound and stamp <= last:
                    continue
                last = stamp
                yield Frame(i, float(stamp), color_image, depth_image, self._K,
                            self._depth_scale, arrived=arrived)
            i += 1

    def _next(self, wait_ms):
        """The next frameset: (ok, frameset, the host's monotonic time it arrived, or None)."""
        if self._queue is None:
            ok, frames = self._pipeline.try_wait_for_frames(wait_ms)
            return ok, frames, None
        ok, frame = self._queue.try_wait_for_frame(wait_ms)
        if not ok:
            return False, None, None
        return True, frame.as_frameset(), self._arrival(frame)

    def _arrival(self, frame):
        """When a queued frame reached the host, on ``time.monotonic()``'s clock: the SDK's
        time of arrival (the system clock, ms), moved over by the two clocks' offset now. None
        where the frame does not carry it (it is then taken as arriving when it is taken)."""
        import time

        value = self._rs.frame_metadata_value.time_of_arrival
        try:
            if not frame.supports_frame_metadata(value):
                return None
            waited = time.time() - frame.get_frame_metadata(value) / 1000.0
        except (RuntimeError, AttributeError):
            return None
        return time.monotonic() - max(waited, 0.0)

    def close(self):
        try:
            self._pipeline.stop()
        except (RuntimeError, AttributeError):
            pass


#: The colour formats read, and how each becomes RGB (by name: pyrealsense2 loads lazily).
_COLOUR_TO_RGB = {
    "rgb8": lambda a: a,
    "bgr8": lambda a: a[..., ::-1],
    "rgba8": lambda a: a[..., :3],
    "bgra8": lambda a: a[..., 2::-1],
    "yuyv": lambda a: cv2.cvtColor(a.reshape(a.shape[0], -1, 2), cv2.COLOR_YUV2RGB_YUYV),
}


def _format_name(fmt):
    """An SDK format's name: rs.format.rgb8 -> 'rgb8'."""
    return str(fmt).removeprefix("format.")


def _rgb(image, fmt):
    # a copy: the SDK reuses the frame's buffer once the frame is let go
    return np.array(_COLOUR_TO_RGB[fmt](image), order="C", copy=True)


def _describe(stream):
    return (f"{stream.stream_name().lower()} {stream.width()}x{stream.height()} "
            f"{_format_name(stream.format())}")


def _has_pyrealsense():
    import importlib.util

    return importlib.util.find_spec("pyrealsense2") is not None


def _pyrealsense():
    try:
        import pyrealsense2 as rs
    except ImportError:
        raise SourceError("reading .db3 files and RealSense cameras needs pyrealsense2: "
                          "pip install 'o3dtrack[camera]'") from None
    return rs


class PlaybackSource(_PipelineSource):
    """A RealSense recording played back through pyrealsense2, as fast as it can be read: a
    ROS2 .db3, or a ROS1 .bag. Depth keeps its own size and intrinsics and colour is aligned to
    it, as from a live camera, whatever size the colour was recorded at."""

    _refused = "not a readable RealSense recording"

    def __init__(self, path):
        super().__init__(str(path))
        self._rs = rs = _pyrealsense()
        if not Path(path).is_file():
            raise SourceError(f"{path}: file not found")
        config = rs.config()
        try:
            config.enable_device_from_file(str(path), repeat_playback=False)
        except RuntimeError as exc:
            raise SourceError(f"{path}: not a readable RealSense recording ({exc})") from None
        self._start(config)
        self._playback = self._profile.get_device().as_playback()
        # the pipeline starts playing in real time, and may drop the first frameset before the
        # playback turns non-real-time: pause, rewind and go on frame by frame
        self._playback.pause()
        self._playback.set_real_time(False)
        try:
            self._playback.seek(datetime.timedelta(0))
        except RuntimeError:  # a file that cannot seek plays on from where it is
            pass
        self._playback.resume()

    def __iter__(self):
        stopped = lambda: self._playback.current_status() == self._rs.playback_status.stopped  # noqa: E731
        return self._frames(stopped, rewound=True)


def colour_mode(depth_size, fps, modes):
    """The colour mode (width, height, fps) to ask of a camera beside depth at ``depth_size``
    and ``fps``, from the camera's RGB8 ``modes``, or None where it has none.

    Tracking uses colour only as the background subtractor's grey level at half the depth's
    size, so the smallest mode at least that large is enough (less to carry over USB and to
    align). The depth's frame rate is preferred, else the fastest below it: a D435's colour
    runs at most 60 FPS beside depth at 90, and a frame that comes without its colour reuses
    the last. Among those, the mode whose shape is nearest the depth's.
    """
    width, height = depth_size
    large = [m for m in modes if 2 * m[0] >= width and 2 * m[1] >= height] or list(modes)
    if not large:
        return None

    def rank(mode):
        w, h, rate = mode
        pace = (0, 0) if rate == fps else (1, -rate) if rate < fps else (2, rate)
        return pace, abs(w / h - width / height), w * h

    return min(large, key=rank)


class RealSenseSource(_PipelineSource):
    """A live RealSense camera: depth (z16) at the size asked, colour (rgb8) at the smallest
    mode that serves tracking (:func:`colour_mode`), aligned to depth.

    Parameters
    ----------
    serial : str or None
        The camera's serial number (the first camera when None).
    width, height : int
        640x480 or 848x480 (the D435's depth modes used here).
    fps : int
    queue : int
        Framesets held while the tracker is busy (:data:`LIVE_QUEUE`); a full queue drops its
        oldest.
    """

    live = True

    def __init__(self, serial=None, width=640, height=480, fps=30, *, queue=LIVE_QUEUE):
        super().__init__(f"realsense:{serial}" if serial else "realsense")
        self._rs = rs = _pyrealsense()
        if (width, height) not in ((640, 480), (848, 480)):
            raise SourceError(f"depth mode {width}x{height} not supported: use 640x480 or 848x480")
        devices = rs.context().query_devices()
        serials = [d.get_info(rs.camera_info.serial_number) for d in devices]
        if not serials:
            raise SourceError("no RealSense camera connected")
        if serial and serial not in serials:
            raise SourceError(f"no RealSense camera with serial {serial} (connected: "
                              f"{', '.join(serials)})")
        config = rs.config()
        if serial:
            config.enable_device(serial)
        config.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        device = devices[serials.index(serial) if serial else 0]
        colour = colour_mode((width, height), fps, _colour_modes(rs, device))
        if colour is not None:
            config.enable_stream(rs.stream.color, colour[0], colour[1], rs.format.rgb8, colour[2])
        self._start(config, queue=queue)
        self._serial = self._profile.get_device().get_info(rs.camera_info.serial_number)

    def _connected(self):
        rs = self._rs
        try:
            return self._serial in [d.get_info(rs.camera_info.serial_number)
                                    for d in rs.context().query_devices()]
        except RuntimeError:
            return False

    def __iter__(self):
        return self._frames(lambda: False)


def _colour_modes(rs, device):
    """The RGB8 colour modes (width, height, fps) a RealSense device offers."""
    modes = set()
    for sensor in device.query_sensors():
        for profile in sensor.get_stream_profiles():
            if profile.stream_type() == rs.stream.color and profile.format() == rs.format.rgb8:
                video = profile.as_video_stream_profile()
                modes.add((video.width(), video.height(), profile.fps()))
    return sorted(modes)


def open_source(spec, *, width=640, height=480, fps=30, queue=None, depth_topic=None,
                color_topic=None, color=False):
    """The source named by ``spec``: a frame folder; a bag (``*.bag``, ``*.db3``, ``*.mcap``,
    or a ROS2 bag folder), librealsense's or realsense-ros's, told apart by its topics; or
    ``realsense[:SERIAL]`` (``width``, ``height``, ``fps`` and ``queue`` are a live camera's;
    ``queue`` None: :data:`LIVE_QUEUE`). ``depth_topic`` and ``color_topic`` pick a ROS bag's
    topics; ``color`` has a frame folder decode its colour images too (the other sources always
    give colour)."""
    text = str(spec)
    if text == "realsense" or text.startswith("realsense:"):
        serial = text.partition(":")[2] or None
        return RealSenseSource(serial, width, height, fps,
                               queue=LIVE_QUEUE if queue is None else queue)
    path = Path(text)
    if not path.exists():
        raise SourceError(f"{path}: not found (expected a recording folder, a .bag, .db3 or "
                          ".mcap, a ROS2 bag folder or realsense[:SERIAL])")
    fmt = bag_format(path)
    if fmt is not None:
        if bag_reader(path) == "ros":
            return RosBagSource(path, depth_topic=depth_topic, color_topic=color_topic)
        if fmt == "ros1":
            # the SDK reads more bags than Open3D's reader, and keeps depth at its own size
            return PlaybackSource(path) if _has_pyrealsense() else BagSource(path)
        return PlaybackSource(path)
    if path.is_dir():
        return FolderSource(path, color=color)
    raise SourceError(f"{path}: unknown source (expected a recording folder, a .bag, .db3 or "
                      ".mcap, a ROS2 bag folder or realsense[:SERIAL])")


def write_db3(path, frames, fps=30, *, streams=("depth", "color")):
    """Record frames into a RealSense .db3 through pyrealsense2's software device and recorder.

    What a D435 would have recorded: a z16 depth stream and an rgb8 colour stream. Colour of the
    depth's size shares its intrinsics (already aligned); colour of another size (a frame's
    ``color`` resized, as a 1920x1080 colour stream beside 1280x720 depth) gets them scaled, at
    the same viewpoint. Used to make test files that the real SDK plays back.

    Parameters
    ----------
    path : str or Path, ending in .db3
    frames : iterable of Frame
    fps : int
    streams : the streams to record, of "depth" and "color"
    """
    import time

    rs = _pyrealsense()
    frames = iter(frames)
    first = next(frames)
    kinds = {"depth": ("Depth", rs.stream.depth, rs.format.z16, 2, first.depth.shape),
             "color": ("Color", rs.stream.color, rs.format.rgb8, 3, first.color.shape[:2])}
    h, w = first.depth.shape
    units = 1.0 / first.depth_scale
    device = rs.software_device()
    sensors, profiles, bpps = [], [], []
    for uid, (name, kind, fmt, bpp, (hs, ws)) in enumerate(kinds[s] for s in streams):
        K = first.K * np.array([[ws / w], [hs / h], [1.0]])
        intrinsics = rs.intrinsics()
        intrinsics.width, intrinsics.height = ws, hs
        intrinsics.fx, intrinsics.fy = K[0, 0], K[1, 1]
        intrinsics.ppx, intrinsics.ppy = K[0, 2], K[1, 2]
        intrinsics.model, intrinsics.coeffs = rs.distortion.none, [0.0] * 5
        stream = rs.video_stream()
        stream.type, stream.index, stream.uid = kind, 0, uid
        stream.width, stream.height, stream.fps, stream.bpp, stream.fmt = ws, hs, fps, bpp, fmt
        stream.intrinsics = intrinsics
        sensor = device.add_sensor(name)
        profiles.append(sensor.add_video_stream(stream))
        sensors.append(sensor)
        bpps.append(bpp)
        if kind == rs.stream.depth:
            sensor.add_read_only_option(rs.option.depth_units, units)
    if len(profiles) == 2:  # one viewpoint: what aligning colour to depth needs to know
        same = rs.extrinsics()
        same.rotation, same.translation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], [0.0, 0.0, 0.0]
        profiles[0].register_extrinsics_to(profiles[1], same)
    recorder = rs.recorder(str(path), device)
    for sensor, profile in zip(sensors, profiles):
        sensor.open(profile)
        sensor.start(lambda f: None)
    keep = []  # the SDK reads the pixels after on_video_frame returns
    for frame in [first, *frames]:
        images = {"depth": np.ascontiguousarray(frame.depth, np.uint16),
                  "color": np.ascontiguousarray(frame.color)}
        for sensor, profile, name, bpp in zip(sensors, profiles, streams, bpps):
            image = images[name]
            out = rs.software_video_frame()
            out.pixels, out.stride, out.bpp = image, image.shape[1] * bpp, bpp
            out.timestamp = frame.timestamp * 1000.0
            out.domain = rs.timestamp_domain.hardware_clock
            out.frame_number = frame.index
            out.profile = profile.as_video_stream_profile()
            if name == "depth":
                out.depth_units = units
            sensor.on_video_frame(out)
            keep.append(image)
        time.sleep(0.005)  # the recorder writes on its own thread: a shorter pause loses frames
    time.sleep(0.5)
    for sensor in sensors:
        sensor.stop()
        sensor.close()
    del recorder
