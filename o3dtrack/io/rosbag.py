"""realsense-ros recordings: ROS1 .bag, ROS2 .db3 and MCAP bags of ``sensor_msgs`` images.

A lab's RealSense data is mostly recorded with realsense-ros (``rosbag record``, ``ros2 bag
record``): a depth topic and a colour topic of ``sensor_msgs/Image`` (or ``CompressedImage``),
each with its ``camera_info``. :class:`RosBagSource` reads them with ``rosbags`` (pure Python, no
ROS install; the ``ros`` extra) as any other source, and :func:`write_ros_bag` writes frames the
same way (a frame folder converted to a bag, and the tests' bags).

A bag that librealsense wrote (the RealSense Viewer, ``rs.recorder``) is a ROS bag too, of its own
layout (a ``/file_version`` topic, streams under ``/device_N/sensor_M/``); :func:`bag_kind` tells
the two apart by their topics, since both end in .bag or .db3.

Depth comes in millimetres (``16UC1``, ``mono16``) or metres (``32FC1``), and becomes the
frames' uint16 at 1000 units per metre. Depth aligned to colour (realsense-ros's
``aligned_depth_to_color`` topic) has the colour camera's intrinsics, and the colour is used as
it is. Depth in its own camera gets the colour registered onto it through the transform between
the two optical frames in ``/tf_static`` (identity where the bag has none), so that colour is
aligned to depth as from every other source.
"""

from __future__ import annotations

import re
import shutil
import sqlite3
import struct
from collections import deque
from pathlib import Path

import cv2
import numpy as np

from o3dtrack.errors import SourceError
from o3dtrack.io.recording import Frame
from o3dtrack.io.stream import BadFrame, Source

#: Depth topics realsense-ros publishes, most wanted first (ROS2 wrapper 4.x, then 3.x and ROS1).
DEPTH_TOPICS = ("aligned_depth_to_color/image_raw", "depth/image_rect_raw", "depth/image_raw")
#: Its colour topics, most wanted first.
COLOR_TOPICS = ("color/image_raw", "color/image_rect_color", "color/image_rect_raw")
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF_STATIC = "/tf_static"
#: Depth units per metre of the frames a bag becomes (realsense-ros's 16UC1 is in millimetres).
DEPTH_SCALE = 1000.0
_FORMATS = {".bag": "ros1", ".db3": "ros2", ".mcap": "mcap"}
_KIND_NAMES = {"ros1": "ROS1 bag", "ros2": "ROS2 bag (.db3)", "mcap": "ROS2 bag (MCAP)"}
_CONTAINERS = {"ros1": "ROS1 .bag", "ros2": "ROS2 .db3", "mcap": "ROS2 MCAP"}
_LIBREALSENSE = re.compile(r"^/device_\d+/")


def _rosbags():
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:
        raise SourceError("reading ROS bags needs rosbags: pip install 'o3dtrack[ros]'") from exc
    return AnyReader, Stores, get_typestore


def bag_format(path):
    """``ros1``, ``ros2`` or ``mcap`` by the file's name or, for a folder, the storage files
    its ``metadata.yaml`` sits beside; None for anything else."""
    path = Path(path)
    if path.is_dir():
        if not (path / "metadata.yaml").is_file():
            return None
        return "mcap" if any(path.glob("*.mcap")) else "ros2"
    return _FORMATS.get(path.suffix.lower())


def _sqlite_topics(path):
    """The topic names of a .db3 file read straight from its table (a librealsense .db3 is
    read this way too, without rosbags)."""
    try:
        with sqlite3.connect(f"file:{path}?immutable=1", uri=True) as db:
            return [name for (name,) in db.execute("SELECT name FROM topics")]
    except sqlite3.Error:
        return None


def looks_librealsense(path):
    """Whether a bag is in librealsense's layout, by a look that needs no rosbags and no whole
    file: a .db3's topics table, or the start of a .bag, where librealsense writes its
    ``/file_version`` connection first (a bag cut short keeps it)."""
    path = Path(path)
    fmt = bag_format(path)
    if fmt == "ros2" and path.is_file():
        return _librealsense_topics(_sqlite_topics(path) or [])
    if fmt == "ros1" and path.is_file():
        try:
            with open(path, "rb") as f:
                head = f.read(1 << 16)
        except OSError:
            return False
        return b"/file_version" in head
    return False


def bag_kind(path):
    """What recorded a bag: ``"librealsense"`` (the RealSense SDK's own layout), ``"ros"``
    (sensor_msgs topics, realsense-ros or any other driver) or None (not a bag this reads, or
    unreadable). Told by the topics, not the name."""
    path = Path(path)
    if bag_format(path) is None or not path.exists():
        return None
    if looks_librealsense(path):
        return "librealsense"
    try:
        with _Bag(path) as bag:
            return "librealsense" if _librealsense_topics(bag.topics) else "ros"
    except SourceError:
        return None


def _librealsense_topics(topics):
    """Whether topic names are librealsense's layout: its ``/file_version``, or streams under
    ``/device_N/``."""
    return "/file_version" in topics or any(_LIBREALSENSE.match(t) for t in topics)


def bag_reader(path):
    """Which reader opens a bag: ``"ros"`` (:class:`RosBagSource`) or ``"librealsense"``
    (pyrealsense2's playback); a bag neither can open raises SourceError with rosbags' reason
    (or what to install), in one line."""
    kind = bag_kind(path)
    if kind is None:
        problem = open_problem(path) or "not a bag"
        raise SourceError(f"{path}: not a readable RealSense recording or ROS bag; {problem}")
    return kind


def open_problem(path):
    """Why rosbags cannot open ``path`` (one line), or None where it can."""
    try:
        with _Bag(path):
            return None
    except SourceError as exc:
        return getattr(exc, "reason", None) or str(exc).removeprefix(f"{path}: ")


def is_ros_bag(path):
    """True for a bag of sensor_msgs images that is not librealsense's own layout."""
    return bag_kind(path) == "ros"


class _Bag:
    """A bag opened with rosbags: its topics ({name: (type, count)}) and messages."""

    def __init__(self, path):
        AnyReader, Stores, get_typestore = _rosbags()
        from rosbags.highlevel import AnyReaderError
        from rosbags.rosbag1 import ReaderError as Reader1Error
        from rosbags.rosbag2 import ReaderError as Reader2Error

        self.path = Path(path)
        self.format = bag_format(self.path)
        store = Stores.ROS1_NOETIC if self.format == "ros1" else Stores.ROS2_HUMBLE
        #: What reading a damaged bag may raise, at opening or part way.
        self.errors = (AnyReaderError, Reader1Error, Reader2Error, OSError, AssertionError,
                       KeyError, ValueError, IndexError, struct.error, sqlite3.Error)
        try:
            self._reader = AnyReader([self.path], default_typestore=get_typestore(store))
            self._reader.open()
        except self.errors as exc:
            reason = str(exc).strip() or type(exc).__name__
            error = SourceError(f"{self.path}: not a readable {_KIND_NAMES[self.format]} "
                                f"({reason})")
            error.reason = f"read as a {_KIND_NAMES[self.format]}: {reason}"
            raise error from None
        self.topics = {}
        for connection in self._reader.connections:
            _, count = self.topics.get(connection.topic, (None, 0))
            self.topics[connection.topic] = (connection.msgtype, count + connection.msgcount)
        self.start_ns, self.end_ns = self._reader.start_time, self._reader.end_time

    def messages(self, topics):
        """(topic, bag time in ns, message) of ``topics``, in bag time order."""
        connections = [c for c in self._reader.connections if c.topic in set(topics)]
        if not connections:
            return
        for connection, stamp, raw in self._reader.messages(connections=connections):
            yield connection.topic, stamp, self._reader.deserialize(raw, connection.msgtype)

    def first(self, topic):
        """The first message of ``topic``, or None."""
        for _, _, message in self.messages([topic]):
            return message
        return None

    def close(self):
        self._reader.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _base(topic):
    """An image topic without image_transport's suffix: the raw topic it is a twin of."""
    return topic.removesuffix("/compressedDepth").removesuffix("/compressed")


def _pick(topics, wanted, names, chosen, *, transports, namespace=""):
    """The image topic to read: ``chosen`` when given, else the first of realsense-ros's
    ``names`` that the bag has (under ``namespace`` first: the depth's camera, for its colour),
    else the only image topic ``wanted`` takes. Of a topic and its image_transport twins, the raw
    image comes first, then ``transports`` in their order."""
    images = {t for t, (typ, _) in topics.items() if typ in (IMAGE, COMPRESSED)}
    if chosen is not None:
        if chosen not in topics:
            raise SourceError(f"no topic {chosen} in the bag; its image topics: "
                              f"{', '.join(sorted(images)) or 'none'}")
        if topics[chosen][0] not in (IMAGE, COMPRESSED):
            raise SourceError(f"{chosen} is a {topics[chosen][0]}, not a sensor_msgs Image or "
                              "CompressedImage")
        return chosen

    def rank(topic):
        suffix = topic[len(_base(topic)):]
        order = ("",) + transports
        return (not topic.startswith(namespace + "/"),
                order.index(suffix) if suffix in order else len(order), topic)

    for name in names:
        found = [t for t in images if _base(t).endswith("/" + name)
                 and (t == _base(t)) == (topics[t][0] == IMAGE)
                 and t[len(_base(t)):] in ("",) + transports]
        if found:
            return min(found, key=rank)
    of_kind = sorted({_base(t) for t in images if wanted(t)})
    if len(of_kind) == 1:
        twins = [t for t in images if _base(t) == of_kind[0]]
        return min(twins, key=rank)
    return None


def _is_depth_topic(topic):
    return "depth" in topic.lower()


def _namespace(depth_topic):
    """The camera's namespace of a depth topic (``/camera/camera`` of
    ``/camera/camera/aligned_depth_to_color/image_raw``)."""
    base = _base(depth_topic)
    for name in DEPTH_TOPICS:
        if base.endswith("/" + name):
            return base[:-len(name) - 1]
    return base.rsplit("/", 2)[0]


def _info_topic(topics, image_topic):
    """The camera_info beside an image topic: ``.../image_raw[/compressed]`` ->
    ``.../camera_info``."""
    base = image_topic.removesuffix("/compressedDepth").removesuffix("/compressed")
    candidate = base.rsplit("/", 1)[0] + "/camera_info"
    if topics.get(candidate, (None,))[0] == CAMERA_INFO:
        return candidate
    return None


def _stamp(message, fallback_ns):
    stamp = getattr(getattr(message, "header", None), "stamp", None)
    if stamp is None or (stamp.sec == 0 and stamp.nanosec == 0):
        return fallback_ns * 1e-9
    return stamp.sec + stamp.nanosec * 1e-9


def _K(info):
    """The 3x3 intrinsic matrix of a CameraInfo (ROS1 spells its fields in capitals)."""
    k = getattr(info, "k", None)
    if k is None:
        k = info.K
    return np.asarray(k, float).reshape(3, 3)


class DecodeError(ValueError):
    """An image message that cannot become a frame's depth or colour."""


def depth_image(message):
    """A depth message's pixels as uint16 millimetres (0: no depth)."""
    if message.__msgtype__ == COMPRESSED:
        return _compressed_depth(message)
    encoding = message.encoding.lower()
    data = np.asarray(message.data, np.uint8)
    if encoding in ("16uc1", "mono16"):
        dtype = ">u2" if message.is_bigendian else "<u2"
        image = _rows(data, message, dtype, 1)
        return image.astype(np.uint16)
    if encoding == "32fc1":
        dtype = ">f4" if message.is_bigendian else "<f4"
        return _metres_to_mm(_rows(data, message, dtype, 1))
    raise DecodeError(f"depth encoding {message.encoding!r} (expected 16UC1, mono16 or 32FC1)")


def _rows(data, message, dtype, channels):
    """An Image message's rows (its ``step`` may pad each) as an array."""
    itemsize = np.dtype(dtype).itemsize * channels
    need = message.step * (message.height - 1) + message.width * itemsize
    if message.step < message.width * itemsize or data.size < need:
        raise DecodeError(f"image data of {data.size} bytes, expected {need} "
                          f"({message.width}x{message.height}, step {message.step})")
    rows = np.lib.stride_tricks.as_strided(data, (message.height, message.width * itemsize),
                                           (message.step, 1))
    image = np.ascontiguousarray(rows).view(dtype)
    return image.reshape(message.height, message.width, channels).squeeze(axis=2) \
        if channels == 1 else image.reshape(message.height, message.width, channels)


def _metres_to_mm(metres):
    metres = np.nan_to_num(np.asarray(metres, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    mm = np.rint(metres * DEPTH_SCALE)
    return np.where((mm > 0) & (mm < 65536), mm, 0).astype(np.uint16)


def _compressed_depth(message):
    """image_transport's compressedDepth: a 12-byte header (format, two floats of inverse-depth
    quantisation) and a PNG; 16UC1 is millimetres as they are, 32FC1 quantised inverse depth."""
    fmt = message.format.lower()
    data = bytes(message.data)
    if "compresseddepth" not in fmt:  # image_transport's plain compressed: a 16-bit PNG
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None or image.ndim != 2 or image.dtype != np.uint16:
            raise DecodeError(f"compressed depth ({message.format!r}) is not a 16-bit grey PNG")
        return image
    if "rvl" in fmt:
        raise DecodeError("compressedDepth rvl is not read; record depth as png or raw")
    png = data[12:] if data[12:16] == b"\x89PNG" else data
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None or image.ndim != 2 or image.dtype != np.uint16:
        raise DecodeError("compressedDepth data is not a 16-bit grey PNG")
    if fmt.startswith("32fc1"):
        quant_a, quant_b = np.frombuffer(data[4:12], "<f4")
        with np.errstate(divide="ignore"):
            metres = np.where(image > 0, quant_a / (image.astype(np.float64) - quant_b), 0.0)
        return _metres_to_mm(metres)
    return image


_TO_RGB = {"rgb8": None, "bgr8": cv2.COLOR_BGR2RGB, "rgba8": cv2.COLOR_RGBA2RGB,
           "bgra8": cv2.COLOR_BGRA2RGB, "mono8": cv2.COLOR_GRAY2RGB, "8uc3": None,
           "yuv422_yuy2": cv2.COLOR_YUV2RGB_YUY2, "yuyv": cv2.COLOR_YUV2RGB_YUY2,
           "uyvy": cv2.COLOR_YUV2RGB_UYVY, "yuv422": cv2.COLOR_YUV2RGB_UYVY}
_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc3": 3,
             "yuv422_yuy2": 2, "yuyv": 2, "uyvy": 2, "yuv422": 2}


def color_image(message):
    """A colour message's pixels as uint8 RGB."""
    if message.__msgtype__ == COMPRESSED:
        image = cv2.imdecode(np.frombuffer(bytes(message.data), np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise DecodeError(f"compressed colour ({message.format!r}) does not decode")
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    encoding = message.encoding.lower()
    if encoding not in _TO_RGB:
        raise DecodeError(f"colour encoding {message.encoding!r} (expected one of "
                          f"{', '.join(sorted(_TO_RGB))})")
    image = _rows(np.asarray(message.data, np.uint8), message, np.uint8, _CHANNELS[encoding])
    code = _TO_RGB[encoding]
    return np.ascontiguousarray(image) if code is None else cv2.cvtColor(image, code)


# ---------------------------------------------------------------------------- tf_static
def _quaternion_matrix(x, y, z, w):
    n = np.sqrt(x * x + y * y + z * z + w * w) or 1.0
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def static_transforms(bag):
    """{(parent, child): 4x4 pose of child in parent} from the bag's /tf_static (metres)."""
    edges = {}
    if TF_STATIC not in bag.topics:
        return edges
    for _, _, message in bag.messages([TF_STATIC]):
        for t in message.transforms:
            T = np.eye(4)
            r, p = t.transform.rotation, t.transform.translation
            T[:3, :3] = _quaternion_matrix(r.x, r.y, r.z, r.w)
            T[:3, 3] = (p.x, p.y, p.z)
            edges[(t.header.frame_id.lstrip("/"), t.child_frame_id.lstrip("/"))] = T
    return edges


def frame_transform(edges, source, target):
    """The 4x4 transform taking points in frame ``source`` to frame ``target`` along the tf
    tree ``edges``, or None where the two are not connected."""
    source, target = source.lstrip("/"), target.lstrip("/")
    graph = {}
    for (parent, child), T in edges.items():
        graph.setdefault(child, []).append((parent, T))  # child -> parent: points child to parent
        graph.setdefault(parent, []).append((child, np.linalg.inv(T)))
    seen, queue = {source}, deque([(source, np.eye(4))])
    while queue:
        frame, T = queue.popleft()
        if frame == target:
            return T
        for other, step in graph.get(frame, ()):
            if other not in seen:
                seen.add(other)
                queue.append((other, step @ T))
    return None


def register_color(depth, K_depth, color, K_color, depth_to_color, depth_scale=DEPTH_SCALE):
    """Colour sampled at every depth pixel's point seen by the colour camera: colour aligned to
    depth (black where a pixel has no depth or falls outside the colour image)."""
    h, w = depth.shape
    v, u = np.nonzero(depth)
    z = depth[v, u] / depth_scale
    points = np.stack([(u - K_depth[0, 2]) * z / K_depth[0, 0],
                       (v - K_depth[1, 2]) * z / K_depth[1, 1], z])
    seen = depth_to_color[:3, :3] @ points + depth_to_color[:3, 3:4]
    out = np.zeros((h, w, 3), np.uint8)
    front = seen[2] > 0
    cu = np.rint(K_color[0, 0] * seen[0] / np.where(front, seen[2], 1) + K_color[0, 2]).astype(int)
    cv = np.rint(K_color[1, 1] * seen[1] / np.where(front, seen[2], 1) + K_color[1, 2]).astype(int)
    inside = front & (cu >= 0) & (cu < color.shape[1]) & (cv >= 0) & (cv < color.shape[0])
    out[v[inside], u[inside]] = color[cv[inside], cu[inside]]
    return out


# ---------------------------------------------------------------------------- the source
class RosBagSource(Source):
    """A realsense-ros bag (ROS1 .bag, ROS2 bag folder, .db3 or .mcap) as a frame source.

    Parameters
    ----------
    path : str or Path
    depth_topic, color_topic : str, optional
        The topics to read (default: realsense-ros's, found by name and type; a bag with one
        depth image topic needs no name). Colour is optional: a bag without it gives black frames.

    Attributes
    ----------
    depth_topic, color_topic : str or None
    aligned : bool
        Depth and colour in one optical frame with one camera model: realsense-ros's
        ``aligned_depth_to_color``, or colour already aligned to depth (a bag ``convert`` wrote).
    registration : str or None
        How colour in another camera comes onto depth, for ``info``.
    """

    def __init__(self, path, *, depth_topic=None, color_topic=None):
        super().__init__(str(path))
        path = Path(path)
        if not path.exists():
            raise SourceError(f"{path}: not found")
        self.start = 0
        self._bag = bag = _Bag(path)
        try:
            self._choose(bag, depth_topic, color_topic)
        except SourceError as exc:
            bag.close()
            raise SourceError(f"{path}: {exc}") from None
        self.length = bag.topics[self.depth_topic][1]

    def _choose(self, bag, depth_topic, color_topic):
        topics = bag.topics
        self.depth_topic = _pick(topics, _is_depth_topic, DEPTH_TOPICS, depth_topic,
                                 transports=("/compressedDepth", "/compressed"))
        if self.depth_topic is None:
            raise SourceError(self._missing("depth"))
        self.color_topic = _pick(topics, lambda t: not _is_depth_topic(t), COLOR_TOPICS,
                                 color_topic, transports=("/compressed",),
                                 namespace=_namespace(self.depth_topic))
        self.depth_info = _info_topic(topics, self.depth_topic)
        if self.depth_info is None:
            raise SourceError(f"no camera_info beside {self.depth_topic} (its intrinsics); "
                              f"topics: {', '.join(sorted(topics))}")
        self.color_info = None if self.color_topic is None else _info_topic(topics, self.color_topic)
        info = bag.first(self.depth_info)
        self.K, self.width, self.height = _K(info), int(info.width), int(info.height)
        self.depth_frame = info.header.frame_id
        self.aligned = "aligned_depth_to_color" in self.depth_topic
        self._color_K = self._to_color = None
        self.registration = None if self.color_topic is None else "as recorded"
        if self.color_topic is not None and not self.aligned:
            color_info = None if self.color_info is None else bag.first(self.color_info)
            if color_info is None:
                self.registration = "resized (no colour camera_info)"
            elif (color_info.header.frame_id == self.depth_frame and np.allclose(_K(color_info), self.K)
                  and (color_info.width, color_info.height) == (self.width, self.height)):
                self.aligned = True  # one optical frame, one camera model: aligned already
            else:
                self._color_K = _K(color_info)
                T = frame_transform(static_transforms(bag), self.depth_frame,
                                    color_info.header.frame_id)
                self._to_color = np.eye(4) if T is None else T
                self.registration = ("registered through /tf_static" if T is not None else
                                     "registered, no /tf_static between the cameras (identity)")
        self.fps = self._rate(bag)

    def _missing(self, kind):
        images = sorted(t for t, (typ, _) in self._bag.topics.items() if typ in (IMAGE, COMPRESSED))
        return (f"no {kind} image topic found (looked for realsense-ros's "
                f"{', '.join(DEPTH_TOPICS)}; pick one with --depth-topic); its image topics: "
                f"{', '.join(images) or 'none'}; all topics: {', '.join(sorted(self._bag.topics))}")

    def _rate(self, bag):
        count = bag.topics[self.depth_topic][1]
        span = (bag.end_ns - bag.start_ns) * 1e-9
        return (count - 1) / span if count > 1 and span > 0 else 30.0

    def start_at(self, index):
        """Begin the stream at frame ``index`` (a resumed run): the frames before are not
        decoded."""
        self.start = int(index)

    def __iter__(self):
        return (frame for frame in self._frames() if frame is not None)

    def _frames(self):
        topics = [self.depth_topic] + ([self.color_topic] if self.color_topic else [])
        colours = deque(maxlen=8)
        pending = deque()  # depth messages waiting for a colour stamp past theirs
        index = 0
        messages = self._bag.messages(topics)
        while True:
            try:
                topic, stamp_ns, message = next(messages)
            except StopIteration:
                break
            except self._bag.errors as exc:  # a bag damaged part way: the stream ends there
                self.ended = f"{self.name}: the bag ends early ({str(exc).strip() or type(exc).__name__})"
                break
            t = _stamp(message, stamp_ns)
            if topic == self.color_topic:
                colours.append((t, message))
                while pending and colours[-1][0] >= pending[0][0]:
                    yield self._frame(index, *pending.popleft(), colours)
                    index += 1
            else:
                pending.append((t, message))
                if self.color_topic is None or len(pending) > 8:
                    yield self._frame(index, *pending.popleft(), colours)
                    index += 1
        while pending:
            yield self._frame(index, *pending.popleft(), colours)
            index += 1

    def _frame(self, index, t, message, colours):
        if index < self.start:
            return None
        try:
            depth = depth_image(message)
            if depth.shape != (self.height, self.width):
                raise DecodeError(f"depth is {depth.shape[1]}x{depth.shape[0]}, its camera_info "
                                  f"says {self.width}x{self.height}")
            color = self._color(depth, t, colours)
        except DecodeError as exc:
            return BadFrame(index, t, str(exc))
        return Frame(index, t, color, depth, self.K.copy(), DEPTH_SCALE)

    def _color(self, depth, t, colours):
        if not colours:
            return np.zeros(depth.shape + (3,), np.uint8)
        _, message = min(colours, key=lambda c: abs(c[0] - t))
        color = color_image(message)
        if self.aligned or self._to_color is None:
            if color.shape[:2] != depth.shape:
                color = cv2.resize(color, depth.shape[::-1], interpolation=cv2.INTER_AREA)
            return color
        return register_color(depth, self.K, color, self._color_K, self._to_color)

    def close(self):
        self._bag.close()


def describe(path, *, depth_topic=None, color_topic=None):
    """What a ROS bag holds, as a JSON-able dict: ``kind`` "ros bag", its ``container``, topics
    (name, type, count), the depth and colour topics a source would read, frames, resolution,
    frame rate, duration and whether depth is aligned to colour (``depth_topic`` and friends
    None where none is found, with the ``problem``)."""
    path = Path(path)
    with _Bag(path) as bag:
        out = {"kind": "ros bag", "path": str(path), "container": _CONTAINERS[bag.format],
               "recorded_by": "librealsense" if _librealsense_topics(bag.topics) else "ros",
               "topics": [{"name": t, "type": typ, "count": n}
                          for t, (typ, n) in sorted(bag.topics.items())],
               "duration_s": max(0.0, (bag.end_ns - bag.start_ns) * 1e-9) if bag.topics else 0.0}
    try:
        source = RosBagSource(path, depth_topic=depth_topic, color_topic=color_topic)
    except SourceError as exc:
        return {**out, "depth_topic": None, "color_topic": None, "frames": 0, "width": None,
                "height": None, "fps": None, "aligned": None, "problem": str(exc)}
    with source:
        return {**out, "depth_topic": source.depth_topic, "color_topic": source.color_topic,
                "frames": source.length, "width": source.width, "height": source.height,
                "fps": round(source.fps, 3), "aligned": source.aligned,
                "registration": source.registration}


# ---------------------------------------------------------------------------- writing
def write_ros_bag(path, frames, *, fmt=None, fps=30.0, namespace=None, aligned=False,
                  depth_encoding="16UC1", compressed=False, progress=None):
    """Write frames as realsense-ros would have recorded them: depth and colour topics with
    their camera_info, at realsense-ros's default names.

    Parameters
    ----------
    path : str or Path
        ``*.bag`` (ROS1), ``*.db3`` (ROS2, sqlite3) or ``*.mcap`` (ROS2, MCAP): one file, which
        any rosbags reader (and ``ros2 bag reindex``, for ``ros2 bag play``) opens.
    frames : iterable of Frame
        Colour aligned to depth, as every source gives them.
    fmt : {"ros1", "ros2", "mcap"}, optional
        Default: by the suffix.
    fps : float
        The stamps of frames that have none of their own (unused when they do).
    namespace : str, optional
        Default ``/camera/camera`` (ROS2 wrapper 4.x), ``/camera`` for ROS1.
    aligned : bool
        False: depth on ``depth/image_rect_raw`` and colour on ``color/image_raw``, both in
        ``camera_depth_optical_frame`` with the depth's intrinsics, since every source's colour
        is aligned to its depth. True: realsense-ros's ``aligned_depth_to_color`` layout, both
        in ``camera_color_optical_frame`` (right for frames whose depth was aligned to colour).
    depth_encoding : {"16UC1", "32FC1"}
    compressed : bool
        Colour as a JPEG CompressedImage and depth as compressedDepth PNG, as image_transport
        records them (depth stays lossless; colour does not).
    progress : callable, optional
        Called with each frame written.

    Returns
    -------
    int
        The frames written.
    """
    _, Stores, get_typestore = _rosbags()
    path = Path(path)
    fmt = fmt or _FORMATS.get(path.suffix.lower())
    if fmt not in ("ros1", "ros2", "mcap"):
        raise SourceError(f"{path}: expected a .bag, .db3 or .mcap name")
    if path.exists():
        raise SourceError(f"{path}: exists already")
    ros1 = fmt == "ros1"
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    namespace = (namespace or ("/camera" if ros1 else "/camera/camera")).rstrip("/")
    depth_name = "aligned_depth_to_color" if aligned else "depth"
    depth_topic = f"{namespace}/{depth_name}/" + ("image_raw" if aligned else "image_rect_raw")
    color_topic = f"{namespace}/color/image_raw"
    depth_frame = "camera_color_optical_frame" if aligned else "camera_depth_optical_frame"
    topics = {
        "depth": depth_topic + ("/compressedDepth" if compressed else ""),
        "depth_info": f"{namespace}/{depth_name}/camera_info",
        "color": color_topic + ("/compressed" if compressed else ""),
        "color_info": f"{namespace}/color/camera_info",
    }
    types = {"depth": COMPRESSED if compressed else IMAGE, "depth_info": CAMERA_INFO,
             "color": COMPRESSED if compressed else IMAGE, "color_info": CAMERA_INFO}
    frames_out = [depth_frame, depth_frame]
    serialize = store.serialize_ros1 if ros1 else store.serialize_cdr
    T = store.types

    def header(t, frame_id, seq):
        stamp = T["builtin_interfaces/msg/Time"](sec=int(t), nanosec=int(round((t % 1) * 1e9)) % 10**9)
        if ros1:
            return T["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id=frame_id)
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def info(h, frame, width, height):
        K = np.asarray(frame.K, float)
        P = np.hstack([K, np.zeros((3, 1))])
        roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                    do_rectify=False)
        fields = dict(header=h, height=height, width=width, distortion_model="plumb_bob",
                      binning_x=0, binning_y=0, roi=roi)
        arrays = dict(d=np.zeros(5), k=K.ravel(), r=np.eye(3).ravel(), p=P.ravel())
        if ros1:
            arrays = {k.upper(): v for k, v in arrays.items()}
        return T[CAMERA_INFO](**fields, **arrays)

    def image(h, pixels, encoding):
        step = pixels.shape[1] * pixels.itemsize * (pixels.shape[2] if pixels.ndim == 3 else 1)
        return T[IMAGE](header=h, height=pixels.shape[0], width=pixels.shape[1],
                        encoding=encoding, is_bigendian=0, step=step,
                        data=np.frombuffer(np.ascontiguousarray(pixels).tobytes(), np.uint8))

    def depth_message(h, depth_mm):
        if compressed:
            ok, png = cv2.imencode(".png", depth_mm)
            head = np.zeros(3, "<i4").tobytes()  # format 0 (INV_DEPTH) and no quantisation
            return T[COMPRESSED](header=h, format="16UC1; compressedDepth png",
                                 data=np.frombuffer(head + png.tobytes(), np.uint8))
        if depth_encoding == "32FC1":
            metres = np.where(depth_mm > 0, depth_mm / DEPTH_SCALE, np.nan).astype("<f4")
            return image(h, metres, "32FC1")
        return image(h, depth_mm.astype("<u2"), "16UC1")

    def color_message(h, rgb):
        if compressed:
            ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                    [cv2.IMWRITE_JPEG_QUALITY, 95])
            return T[COMPRESSED](header=h, format="rgb8; jpeg compressed bgr8",
                                 data=np.frombuffer(jpeg.tobytes(), np.uint8))
        return image(h, rgb, "rgb8")

    tmp = path.with_name(path.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    writer = _writer(fmt, path if ros1 else tmp)
    count = 0
    try:
        with writer:
            connections = {k: writer.add_connection(topics[k], types[k], typestore=store)
                           for k in topics}
            for frame in frames:
                if isinstance(frame, BadFrame):
                    continue
                t = frame.timestamp if np.isfinite(frame.timestamp) else count / fps
                ns = int(round(t * 1e9))
                depth_mm = _to_mm(frame)
                height, width = depth_mm.shape
                messages = {
                    "depth": depth_message(header(t, frames_out[0], count), depth_mm),
                    "depth_info": info(header(t, frames_out[0], count), frame, width, height),
                    "color": color_message(header(t, frames_out[1], count), _rgb(frame)),
                    "color_info": info(header(t, frames_out[1], count), frame, width, height),
                }
                for key, message in messages.items():
                    writer.write(connections[key], ns, serialize(message, types[key]))
                count += 1
                if progress is not None:
                    progress(frame)
    except BaseException:
        # the writer has closed the bag with the frames it got (an interrupted conversion
        # keeps them); a bag of none is no bag
        if count == 0:
            if ros1:
                path.unlink(missing_ok=True)
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            _settle(ros1, fmt, tmp, path)
        raise
    _settle(ros1, fmt, tmp, path)
    return count


def _settle(ros1, fmt, tmp, path):
    """A ROS2 bag written into ``tmp`` moved to ``path`` as its one storage file."""
    if ros1:
        return
    stored = next(tmp.glob("*.db3" if fmt == "ros2" else "*.mcap"), None)
    if stored is not None:
        stored.replace(path)
    shutil.rmtree(tmp, ignore_errors=True)


def _writer(fmt, path):
    if fmt == "ros1":
        from rosbags.rosbag1 import Writer

        return Writer(path)
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
    return Writer(path, version=Writer.VERSION_LATEST, storage_plugin=plugin)


def _to_mm(frame):
    """A frame's depth in millimetres (uint16)."""
    if float(frame.depth_scale) == DEPTH_SCALE:
        return np.asarray(frame.depth, np.uint16)
    return _metres_to_mm(np.asarray(frame.depth, np.float64) / float(frame.depth_scale))


def _rgb(frame):
    if frame.color is not None:
        return np.asarray(frame.color, np.uint8)
    return np.zeros(frame.depth.shape + (3,), np.uint8)
