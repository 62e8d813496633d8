"""Fixture writers for robot logs: real ROS1 and ROS2 bags written with the `rosbags` writers.

The robot drives a scripted path: 2 m straight along +x, a 90 degree left turn on the spot, then 1.5 m along +y.
Odometry at 20 Hz, camera at 10 Hz with header stamps offset from the odometry stamps (so poses must be
interpolated). Each frame's grey level encodes its index (`frame_level`), so a test can tell which frames were kept.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

WIDTH, HEIGHT = 64, 48
SPEED, TURN_RATE = 0.5, math.radians(45)  # m/s, rad/s
START_NS = 1_700_000_000_000_000_000


def pose_at(t: float) -> tuple[float, float, float]:
    """The scripted path: straight 4 s, turn 2 s, straight 3 s."""
    if t <= 4.0:
        return SPEED * t, 0.0, 0.0
    if t <= 6.0:
        return 2.0, 0.0, TURN_RATE * (t - 4.0)
    return 2.0, SPEED * (t - 6.0), math.pi / 2


DURATION = 9.0


def frame_rgb(index: int) -> np.ndarray:
    frame = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    frame[..., 0] = 2 * index  # red channel: index, to tell frames apart after JPEG
    frame[..., 1] = 100
    frame[: HEIGHT // 2, :, 2] = 200  # top half blue: tells rgb from bgr and flips
    return frame


def frame_level(rgb: np.ndarray) -> int:
    return round(float(rgb[..., 0].mean()) / 2)


def _stamp(ts, t_ns: int):
    return ts.types["builtin_interfaces/msg/Time"](sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)


def _header(ts, t_ns: int, frame_id: str):
    header = ts.types["std_msgs/msg/Header"]
    ros1 = {"seq": 0} if "seq" in header.__dataclass_fields__ else {}
    return header(stamp=_stamp(ts, t_ns), frame_id=frame_id, **ros1)


def odometry(ts, t: float):
    types = ts.types
    x, y, yaw = pose_at(t)
    t_ns = START_NS + round(t * 1e9)
    pose = types["geometry_msgs/msg/Pose"](
        position=types["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
        orientation=types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))
    covariance = np.zeros(36, np.float64)
    twist = types["geometry_msgs/msg/Twist"](linear=types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                                             angular=types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0))
    return types["nav_msgs/msg/Odometry"](
        header=_header(ts, t_ns, "odom"), child_frame_id="base_link",
        pose=types["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=covariance),
        twist=types["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=covariance))


def image(ts, t: float, index: int, encoding: str):
    rgb = frame_rgb(index)
    t_ns = START_NS + round(t * 1e9)
    header = _header(ts, t_ns, "camera")
    if encoding == "jpeg":
        ok, jpeg = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
        assert ok
        return ts.types["sensor_msgs/msg/CompressedImage"](header=header, format="jpeg",
                                                          data=np.frombuffer(jpeg.tobytes(), np.uint8))
    pixels = {"rgb8": rgb, "bgr8": rgb[..., ::-1], "mono8": rgb[..., 0]}[encoding]
    channels = 1 if encoding == "mono8" else 3
    return ts.types["sensor_msgs/msg/Image"](
        header=header, height=HEIGHT, width=WIDTH, encoding=encoding, is_bigendian=0, step=WIDTH * channels,
        data=np.ascontiguousarray(pixels).reshape(-1))


def write_bag(path: Path, *, ros: int = 2, encoding: str = "rgb8", image_topic: str = "/camera/image",
              odom_topic: str | None = "/odom", camera_hz: float = 10.0, odom_hz: float = 20.0,
              duration: float = DURATION) -> Path:
    """A bag of the scripted drive. `encoding` rgb8 | bgr8 | mono8 (sensor_msgs/Image) or jpeg (CompressedImage);
    `odom_topic` None leaves odometry out."""
    ts = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)
    image_type = "sensor_msgs/msg/CompressedImage" if encoding == "jpeg" else "sensor_msgs/msg/Image"
    serialize = ts.serialize_ros1 if ros == 1 else ts.serialize_cdr
    messages = []
    if odom_topic:
        for k in range(int(duration * odom_hz) + 1):
            t = k / odom_hz
            messages.append((t, odom_topic, "nav_msgs/msg/Odometry", odometry(ts, t)))
    for k in range(int((duration - 0.1) * camera_hz)):
        t = 0.037 + k / camera_hz  # camera clock offset from odometry: poses need interpolating
        messages.append((t, image_topic, image_type, image(ts, t, k, encoding)))
    messages.sort(key=lambda m: m[0])
    writer = Writer1(path) if ros == 1 else Writer2(path, version=9)
    with writer:
        connections = {}
        for topic, msgtype in dict.fromkeys((m[1], m[2]) for m in messages):
            connections[topic] = writer.add_connection(topic, msgtype, typestore=ts)
        for t, topic, msgtype, msg in messages:
            writer.write(connections[topic], START_NS + round(t * 1e9), serialize(msg, msgtype))
    return path


def truncate(path: Path) -> Path:
    """Cut a bag (ROS1 file, or the storage file of a ROS2 bag folder) to half its size."""
    target = path if path.is_file() else next(p for p in path.iterdir() if p.suffix in (".db3", ".mcap"))
    target.write_bytes(target.read_bytes()[: target.stat().st_size // 2])
    return path
