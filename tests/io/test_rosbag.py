"""realsense-ros bags: written from simulated frames with rosbags' own writers in all three formats,
read back to the same frames and intrinsics; told apart from librealsense's bags; bad bags."""

import numpy as np
import pytest

from o3dtrack.errors import SourceError
from o3dtrack.io.recording import Frame, Recording
from o3dtrack.io.sources import open_source

pytest.importorskip("rosbags")

from o3dtrack.io.rosbag import (  # noqa: E402
    RosBagSource,
    bag_kind,
    describe,
    frame_transform,
    register_color,
    write_ros_bag,
)

FORMATS = {"ros1": ".bag", "ros2": ".db3", "mcap": ".mcap"}


@pytest.fixture(scope="module")
def recording(rig_runs):
    return Recording(rig_runs / "test" / "left")


@pytest.fixture(scope="module")
def frames(recording):
    return [recording.frame(i, mask=False) for i in range(len(recording))]


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("variant", [
    {},
    {"compressed": True},
    {"depth_encoding": "32FC1", "aligned": True},
], ids=["raw", "compressed", "32FC1-aligned-to-colour"])
def test_a_ros_bag_reads_back_to_the_frames_written(tmp_path, frames, recording, fmt, variant):
    path = tmp_path / ("run" + FORMATS[fmt])
    assert write_ros_bag(path, frames, **variant) == len(frames)
    assert bag_kind(path) == "ros"
    source = open_source(path)
    assert isinstance(source, RosBagSource)
    with source:
        got = list(source)
        assert source.aligned  # one optical frame and camera model, either layout
        assert source.length == len(frames)
        assert source.fps == pytest.approx(1 / np.median(np.diff(recording.timestamps)), rel=1e-3)
    assert [f.index for f in got] == list(range(len(frames)))
    for want, have in zip(frames, got):
        np.testing.assert_array_equal(have.depth, want.depth)  # lossless in every encoding
        np.testing.assert_allclose(have.K, recording.K, atol=1e-9)
        assert have.depth_scale == recording.depth_scale == 1000.0
        assert have.timestamp == pytest.approx(want.timestamp, abs=1e-6)
        colour = np.abs(have.color.astype(int) - want.color.astype(int))
        if variant.get("compressed"):
            assert colour.mean() < 2.0  # JPEG at quality 95
        else:
            assert colour.max() == 0


def test_describe_says_what_a_bag_holds(tmp_path, frames, recording):
    path = tmp_path / "run.mcap"
    write_ros_bag(path, frames)
    info = describe(path)
    assert (info["kind"], info["container"], info["recorded_by"]) == ("ros bag", "ROS2 MCAP", "ros")
    assert info["frames"] == len(frames)
    assert (info["width"], info["height"]) == (recording.width, recording.height)
    assert info["depth_topic"] == "/camera/camera/depth/image_rect_raw"
    assert info["color_topic"] == "/camera/camera/color/image_raw"
    assert info["aligned"] is True
    span = recording.timestamps[-1] - recording.timestamps[0]
    assert info["duration_s"] == pytest.approx(span, abs=1e-3)
    assert {t["name"]: t["count"] for t in info["topics"]} == {
        "/camera/camera/depth/camera_info": len(frames),
        "/camera/camera/depth/image_rect_raw": len(frames),
        "/camera/camera/color/camera_info": len(frames),
        "/camera/camera/color/image_raw": len(frames)}


def test_topics_can_be_picked_and_a_wrong_one_is_one_line_naming_those_there(tmp_path, frames):
    path = tmp_path / "run.bag"
    write_ros_bag(path, frames[:3], namespace="/arm_cam")
    with RosBagSource(path, depth_topic="/arm_cam/depth/image_rect_raw",
                      color_topic="/arm_cam/color/image_raw") as source:
        assert len(list(source)) == 3
    with pytest.raises(SourceError) as error:
        RosBagSource(path, depth_topic="/camera/depth/image_rect_raw")
    message = str(error.value)
    assert "\n" not in message and "/camera/depth/image_rect_raw" in message
    assert "/arm_cam/color/image_raw" in message


def test_a_bag_without_depth_says_which_topics_it_has(tmp_path, frames):
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    Image = store.types["sensor_msgs/msg/Image"]
    Header, Time = store.types["std_msgs/msg/Header"], store.types["builtin_interfaces/msg/Time"]
    folder = tmp_path / "colour_only"
    with Writer(folder, version=9) as writer:
        conn = writer.add_connection("/camera/camera/color/image_raw", Image.__msgtype__,
                                     typestore=store)
        rgb = frames[0].color
        msg = Image(header=Header(stamp=Time(sec=1, nanosec=0), frame_id="c"), height=rgb.shape[0],
                    width=rgb.shape[1], encoding="rgb8", is_bigendian=0, step=rgb.shape[1] * 3,
                    data=rgb.reshape(-1))
        writer.write(conn, 10**9, store.serialize_cdr(msg, Image.__msgtype__))
    assert bag_kind(folder) == "ros"  # a ROS2 bag folder, found by its metadata.yaml
    with pytest.raises(SourceError) as error:
        open_source(folder)
    message = str(error.value)
    assert "\n" not in message and "no depth image topic" in message
    assert "/camera/camera/color/image_raw" in message


def test_a_librealsense_db3_is_told_apart_by_its_topics(tmp_path, recording):
    pytest.importorskip("pyrealsense2")
    from o3dtrack.io.sources import PlaybackSource, write_db3

    path = tmp_path / "viewer.db3"
    write_db3(path, [recording.frame(i) for i in range(3)])
    assert bag_kind(path) == "librealsense"
    with open_source(path) as source:
        assert isinstance(source, PlaybackSource)


def test_colour_in_its_own_camera_is_registered_onto_depth_through_the_transform():
    """A plane 1 m away, seen by a depth camera and by a colour camera 50 mm to its right whose
    image is striped by the world's x: after registration every depth pixel has the stripe of
    its own point, which the unregistered image gets wrong by the offset."""
    h, w = 120, 160
    K = np.array([[150.0, 0, w / 2], [0, 150.0, h / 2], [0, 0, 1]])
    depth = np.full((h, w), 1000, np.uint16)
    offset = 0.05
    u = np.arange(w)
    x_colour = (u - K[0, 2]) / K[0, 0]  # x of each colour column on the plane, colour frame
    x_world = x_colour + offset  # the colour camera sits at x = +offset in the depth frame
    stripes = ((np.floor(x_world / 0.1) % 2) * 255).astype(np.uint8)
    colour = np.repeat(np.repeat(stripes[None, :, None], h, 0), 3, 2)
    edges = {("camera_link", "camera_depth_optical_frame"): np.eye(4),
             ("camera_link", "camera_color_optical_frame"): np.eye(4)}
    edges[("camera_link", "camera_color_optical_frame")][0, 3] = offset
    T = frame_transform(edges, "camera_depth_optical_frame", "camera_color_optical_frame")
    np.testing.assert_allclose(T[:3, 3], [-offset, 0, 0])
    got = register_color(depth, K, colour, K, T)
    x_depth = (u - K[0, 2]) / K[0, 0]
    want = ((np.floor(x_depth / 0.1) % 2) * 255).astype(np.uint8)
    inside = (x_depth - offset) * K[0, 0] + K[0, 2] >= 0.5  # columns the colour camera sees
    assert np.mean(got[h // 2, inside, 0] == want[inside]) > 0.9
    assert np.mean(colour[h // 2, inside, 0] == want[inside]) < 0.6


def test_a_frame_with_another_depth_scale_is_written_in_millimetres(tmp_path, frames):
    frame = frames[0]
    scaled = Frame(0, 0.0, frame.color, (frame.depth.astype(np.uint32) * 4).clip(0, 65535)
                   .astype(np.uint16), frame.K, 4000.0)
    path = tmp_path / "scaled.db3"
    write_ros_bag(path, [scaled])
    with open_source(path) as source:
        (got,) = list(source)
    keep = frame.depth < 16000
    np.testing.assert_array_equal(got.depth[keep], frame.depth[keep])


def test_a_resumed_bag_starts_at_the_frame_asked_for(tmp_path, frames):
    path = tmp_path / "run.db3"
    write_ros_bag(path, frames)
    with open_source(path) as source:
        source.start_at(4)
        got = list(source)
    assert [f.index for f in got] == list(range(4, len(frames)))
    np.testing.assert_array_equal(got[0].depth, frames[4].depth)


def test_the_lossless_twin_of_a_depth_topic_is_read_and_colour_from_the_depths_camera(tmp_path,
                                                                                     frames):
    """image_transport records a topic's compressed twins beside it, and a bag may hold two
    cameras: depth is read from compressedDepth (a lossless PNG), colour from the same camera."""
    from o3dtrack.io.rosbag import COMPRESSED, IMAGE, _is_depth_topic, _namespace, _pick

    names = ["/right/depth/image_rect_raw/compressed", "/right/depth/image_rect_raw/compressedDepth",
             "/left/color/image_raw", "/right/color/image_raw", "/right/color/image_raw/compressed",
             "/left/depth/image_rect_raw"]
    topics = {n: (COMPRESSED if n.endswith(("compressed", "compressedDepth")) else IMAGE, 1)
              for n in names}
    depth = _pick({k: v for k, v in topics.items() if not k.startswith("/left/depth")},
                  _is_depth_topic, ("depth/image_rect_raw",), None,
                  transports=("/compressedDepth", "/compressed"))
    assert depth == "/right/depth/image_rect_raw/compressedDepth"
    colour = _pick(topics, lambda t: not _is_depth_topic(t), ("color/image_raw",), None,
                   transports=("/compressed",), namespace=_namespace(depth))
    assert colour == "/right/color/image_raw"
    assert _namespace("/left/depth/image_rect_raw") == "/left"


def test_compressed_depth_in_metres_decodes_to_millimetres():
    """image_transport's 32FC1 compressedDepth: inverse depth quantised into a 16-bit PNG, with
    its two quantisation constants in the header."""
    import struct

    import cv2

    from o3dtrack.io.rosbag import depth_image

    class Message:
        __msgtype__ = "sensor_msgs/msg/CompressedImage"
        format = "32FC1; compressedDepth png"

    depth_m = np.array([[0.5, 1.0], [2.0, 0.0]])
    quant_a, depth_max = 100.0 * (10.0 + 1.0), 10.0
    quant_b = -quant_a / depth_max
    inverse = np.where(depth_m > 0, quant_a / np.where(depth_m > 0, depth_m, 1) + quant_b, 0)
    _, png = cv2.imencode(".png", np.rint(inverse).astype(np.uint16))
    Message.data = struct.pack("<iff", 0, quant_a, quant_b) + png.tobytes()
    got = depth_image(Message())
    assert got.dtype == np.uint16 and got[1, 1] == 0
    np.testing.assert_allclose(got[depth_m > 0], depth_m[depth_m > 0] * 1000, atol=2)


def test_a_damaged_bag_is_one_line_at_once_and_one_damaged_part_way_ends_the_stream(tmp_path,
                                                                                   frames):
    import time

    bag = tmp_path / "run.bag"
    write_ros_bag(bag, frames)
    data = bytearray(bag.read_bytes())
    data[: len(data) // 2] = b"\xff" * (len(data) // 2)
    bag.write_bytes(bytes(data))
    start = time.monotonic()
    with pytest.raises(SourceError) as error:
        open_source(bag)
    assert time.monotonic() - start < 20 and "\n" not in str(error.value)
    assert "not a readable" in str(error.value)

    # sqlite reads its whole index on opening; damage met later, in the pages of the messages,
    # comes up as the stream is read
    import sqlite3

    db3 = tmp_path / "run.db3"
    write_ros_bag(db3, frames)
    with open_source(db3) as source:
        messages = source._bag.messages

        def damaged(topics):
            for k, message in enumerate(messages(topics)):
                if k == 12:
                    raise sqlite3.DatabaseError("database disk image is malformed")
                yield message

        source._bag.messages = damaged
        got = list(source)
    assert 0 < len(got) < len(frames)
    assert "ends early (database disk image is malformed)" in source.ended
