"""Write RGB-D bags from simulated frames with rosbags' own writers and typestores (tests and the bag benchmark).

Independent of the reader under test: messages are built field by field from rosbags' typestore classes, the
compressedDepth payload follows ``compressed_depth_image_transport``'s layout (12-byte header: int32 format, two
float32 quantisation parameters; then a 16-bit PNG), and the TF tree is a RealSense driver's:
``map -> base_link`` (moving, on ``/tf``), ``base_link -> camera_link -> camera_color_frame ->
camera_color_optical_frame`` (static, on ``/tf_static``), so the optical frame's pose is the source camera pose.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

REALSENSE = {
    "color": "/camera/color/image_raw",
    "color_info": "/camera/color/camera_info",
    "depth": "/camera/aligned_depth_to_color/image_raw",
    "depth_info": "/camera/aligned_depth_to_color/camera_info",
    "color_frame": "camera_color_optical_frame",
    "depth_frame": "camera_color_optical_frame",
}
REALSENSE_RAW_DEPTH = {
    "depth": "/camera/depth/image_rect_raw",
    "depth_info": "/camera/depth/camera_info",
    "depth_frame": "camera_depth_optical_frame",
}
AZURE_CHAIN = [
    ("base_link", "camera_base", (0.05, 0.0, 0.40), (0.0, 0.0, 0.0, 1.0)),
    ("camera_base", "rgb_camera_link", (0.0, -0.032, 0.0), (-0.5, 0.5, -0.5, 0.5)),
]
"""An Azure Kinect driver's tree below the robot: the color camera's frame is already optical."""
AZURE = {
    "color": "/rgb/image_raw",
    "color_info": "/rgb/camera_info",
    "depth": "/depth_to_rgb/image_raw",
    "depth_info": "/depth_to_rgb/camera_info",
    "color_frame": "rgb_camera_link",
    "depth_frame": "rgb_camera_link",
}
OPTICAL_IN_LINK = np.array([-0.5, 0.5, -0.5, 0.5])
"""Quaternion (x y z w) of an optical frame (z forward, x right, y down) in its link frame (x forward, z up)."""


def quaternion(m: np.ndarray) -> np.ndarray:
    """``x y z w`` of a rotation matrix (Shepperd's method)."""
    r = np.asarray(m, np.float64)[:3, :3]
    tr = np.trace(r)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        q = [0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
    elif r[1, 1] > r[2, 2]:
        s = np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        q = [(r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
    else:
        s = np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        q = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s, (r[1, 0] - r[0, 1]) / s]
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def matrix(t: Sequence[float], q: Sequence[float]) -> np.ndarray:
    """4x4 transform of a translation and an ``x y z w`` quaternion."""
    x, y, z, w = np.asarray(q, np.float64) / np.linalg.norm(q)
    m = np.eye(4)
    m[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    m[:3, 3] = t
    return m


STATIC_CHAIN = [
    ("base_link", "camera_link", (0.10, 0.02, 0.30), (0.0, 0.0, 0.0871557, 0.9961947)),  # 10 deg yaw on a mast
    ("camera_link", "camera_color_frame", (0.0, 0.015, 0.0), (0.0, 0.0, 0.0, 1.0)),
    ("camera_color_frame", "camera_color_optical_frame", (0.0, 0.0, 0.0), tuple(OPTICAL_IN_LINK)),
]
"""The static camera-to-body transforms of the RealSense tree (parent, child, t, q)."""


def base_from_optical(chain: Sequence[tuple[str, str, Any, Any]] = STATIC_CHAIN) -> np.ndarray:
    """``T_base_optical`` of a static chain."""
    m = np.eye(4)
    for _, _, t, q in chain:
        m = m @ matrix(t, q)
    return m


@dataclass
class BagSpec:
    """What to write."""

    storage: str = "ros1"
    """``ros1``, ``sqlite3`` or ``mcap``."""
    color: str = "rgb8"
    """Image encoding (``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``, ``mono8``) or ``jpeg`` / ``png`` (CompressedImage)."""
    depth: str = "16UC1"
    """``16UC1``, ``32FC1``, ``cd16`` / ``cd32`` (compressedDepth of 16UC1 / 32FC1)."""
    poses: str = "tf"
    """``tf`` (map -> base_link + the static chain), ``pose_stamped`` (the optical frame's own pose, no TF),
    ``odometry`` / ``transform_stamped`` (odom -> base_link + the static chain on /tf_static), ``pose_stamped_body``
    (a PoseStamped of base_link + the static chain), ``none``."""
    names: dict[str, str] = field(default_factory=lambda: dict(REALSENSE))
    extra_color: str | None = None
    """A second color topic (same images)."""
    distractors: bool = False
    """Also write an infrared mono8 topic and an IMU-like unrelated topic."""
    tf_from: int = 0
    """First frame whose pose is in the TF / pose topic (earlier frames have none)."""
    start: float = 1_700_000_000.0
    period: float = 1 / 30
    depth_offset: float = 0.003
    """Depth header stamp minus color header stamp, seconds."""
    depth_delay: float = 0.040
    """Depth receive time minus its header stamp (beyond a frame period: depth arrives after the next color)."""
    camera_info: bool = True
    depth_frames: list[Any] | None = None
    """Frames of a separate depth camera (unregistered depth): their depth and intrinsics are written instead."""
    depth_static: tuple[str, str, Any, Any] | None = None
    """A static TF edge for the depth camera (parent, child, t, q)."""
    distortion: tuple[str, list[float]] | None = None
    """CameraInfo distortion of the color camera (the images are written as given)."""
    chain: list[tuple[str, str, Any, Any]] = field(default_factory=lambda: list(STATIC_CHAIN))
    """The static body-to-camera chain (its last child is the color images' frame)."""


def _typestore(ros1: bool) -> Any:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in store.types:
        store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    return store


class _Messages:
    def __init__(self, store: Any, ros1: bool) -> None:
        self.s, self.ros1 = store, ros1
        self.T = store.types

    def header(self, stamp: float, frame: str) -> Any:
        sec = int(np.floor(stamp))
        time = self.T["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((stamp - sec) * 1e9)))
        if self.ros1:
            return self.T["std_msgs/msg/Header"](seq=0, stamp=time, frame_id=frame)
        return self.T["std_msgs/msg/Header"](stamp=time, frame_id=frame)

    def image(self, stamp: float, frame: str, array: np.ndarray, encoding: str) -> Any:
        a = np.ascontiguousarray(array)
        h, w = a.shape[:2]
        step = a.strides[0]
        data = np.frombuffer(a.tobytes(), np.uint8)
        return self.T["sensor_msgs/msg/Image"](
            header=self.header(stamp, frame), height=h, width=w, encoding=encoding, is_bigendian=0, step=step, data=data
        )

    def compressed(self, stamp: float, frame: str, data: bytes, fmt: str) -> Any:
        return self.T["sensor_msgs/msg/CompressedImage"](
            header=self.header(stamp, frame), format=fmt, data=np.frombuffer(data, np.uint8)
        )

    def camera_info(self, stamp: float, frame: str, k: Any, model: str = "plumb_bob", d: Any = None) -> Any:
        kmat = np.array([k.fx, 0, k.cx, 0, k.fy, k.cy, 0, 0, 1], np.float64)
        pmat = np.array([k.fx, 0, k.cx, 0, 0, k.fy, k.cy, 0, 0, 0, 1, 0], np.float64)
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        d = np.asarray([0.0] * 5 if d is None else d, np.float64)
        names = ("D", "K", "R", "P") if self.ros1 else ("d", "k", "r", "p")
        fields = dict(zip(names, (d, kmat, np.eye(3).reshape(-1), pmat), strict=True))
        return self.T["sensor_msgs/msg/CameraInfo"](
            header=self.header(stamp, frame),
            height=k.height,
            width=k.width,
            distortion_model=model,
            binning_x=0,
            binning_y=0,
            roi=roi,
            **fields,
        )

    def transform(self, stamp: float, parent: str, child: str, m: np.ndarray) -> Any:
        t, q = m[:3, 3], quaternion(m)
        return self.T["geometry_msgs/msg/TransformStamped"](
            header=self.header(stamp, parent),
            child_frame_id=child,
            transform=self.T["geometry_msgs/msg/Transform"](
                translation=self.T["geometry_msgs/msg/Vector3"](x=t[0], y=t[1], z=t[2]),
                rotation=self.T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
            ),
        )

    def tf(self, transforms: list[Any]) -> Any:
        return self.T["tf2_msgs/msg/TFMessage"](transforms=transforms)

    def pose(self, m: np.ndarray) -> Any:
        t, q = m[:3, 3], quaternion(m)
        return self.T["geometry_msgs/msg/Pose"](
            position=self.T["geometry_msgs/msg/Point"](x=t[0], y=t[1], z=t[2]),
            orientation=self.T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        )

    def pose_stamped(self, stamp: float, frame: str, m: np.ndarray) -> Any:
        return self.T["geometry_msgs/msg/PoseStamped"](header=self.header(stamp, frame), pose=self.pose(m))

    def odometry(self, stamp: float, frame: str, child: str, m: np.ndarray) -> Any:
        cov = np.zeros(36)
        twist = self.T["geometry_msgs/msg/Twist"](
            linear=self.T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
            angular=self.T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
        )
        return self.T["nav_msgs/msg/Odometry"](
            header=self.header(stamp, frame),
            child_frame_id=child,
            pose=self.T["geometry_msgs/msg/PoseWithCovariance"](pose=self.pose(m), covariance=cov),
            twist=self.T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov),
        )

    def imu(self, stamp: float) -> Any:
        v = self.T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=9.8)
        q = self.T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
        cov = np.zeros(9)
        return self.T["sensor_msgs/msg/Imu"](
            header=self.header(stamp, "camera_imu_optical_frame"),
            orientation=q,
            orientation_covariance=cov,
            angular_velocity=v,
            angular_velocity_covariance=cov,
            linear_acceleration=v,
            linear_acceleration_covariance=cov,
        )


def compressed_depth(depth_m: np.ndarray, original: str, depth_max: float = 10.0, quantization: float = 100.0) -> bytes:
    """A compressedDepth payload (``compressed_depth_image_transport``'s PNG codec) of a metres depth image."""
    if original == "16UC1":
        png = cv2.imencode(".png", np.rint(depth_m * 1000).astype(np.uint16))[1].tobytes()
        return struct.pack("<iff", 0, 0.0, 0.0) + png
    quant_a = quantization * (quantization + 1.0)
    quant_b = 1.0 - quant_a / depth_max
    valid = (depth_m > 0) & (depth_m < depth_max)
    inverse = np.zeros(depth_m.shape, np.uint16)
    inverse[valid] = np.rint(quant_a / depth_m[valid] + quant_b).astype(np.uint16)
    png = cv2.imencode(".png", inverse)[1].tobytes()
    return struct.pack("<iff", 0, quant_a, quant_b) + png


def compressed_depth_tolerance(depth_m: np.ndarray, quantization: float = 100.0) -> np.ndarray:
    """Largest decoding error (metres) of the 32FC1 compressedDepth codec: half a step of the quantised inverse."""
    quant_a = quantization * (quantization + 1.0)
    return 0.5001 * depth_m.astype(np.float64) ** 2 / quant_a + 1e-6


def stamps(spec: BagSpec, count: int) -> np.ndarray:
    """Color header stamps of the frames (seconds)."""
    return spec.start + spec.period * np.arange(count)


def write_bag(path: Path, frames: Sequence[Any], spec: BagSpec) -> Path:
    """Write ``frames`` (o2vmap Frames: rgb, depth, pose, intrinsics) into a bag at ``path``."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    ros1 = spec.storage == "ros1"
    store = _typestore(ros1)
    m = _Messages(store, ros1)
    if ros1:
        writer: Any = Writer1(path)
    else:
        plugin = StoragePlugin.MCAP if spec.storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(path, version=9, storage_plugin=plugin)
    serialize = store.serialize_ros1 if ros1 else store.serialize_cdr
    queue: list[tuple[float, str, Any, str]] = []  # (receive time, topic, message, type)
    names = spec.names
    color_type = "sensor_msgs/msg/CompressedImage" if spec.color in ("jpeg", "png") else "sensor_msgs/msg/Image"
    depth_type = "sensor_msgs/msg/CompressedImage" if spec.depth.startswith("cd") else "sensor_msgs/msg/Image"
    color_topic = names["color"] + ("/compressed" if color_type.endswith("CompressedImage") else "")
    depth_topic = names["depth"] + ("/compressedDepth" if depth_type.endswith("CompressedImage") else "")
    times = stamps(spec, len(frames))
    chain = base_from_optical(spec.chain)
    for i, frame in enumerate(frames):
        t = float(times[i])
        cframe = names["color_frame"]
        if spec.color in ("jpeg", "png"):
            ext = ".jpg" if spec.color == "jpeg" else ".png"
            data = cv2.imencode(ext, cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))[1].tobytes()
            color_msg = m.compressed(t, cframe, data, f"rgb8; {spec.color} compressed bgr8")
        else:
            code = {"rgb8": None, "bgr8": cv2.COLOR_RGB2BGR, "rgba8": cv2.COLOR_RGB2RGBA, "bgra8": cv2.COLOR_RGB2BGRA}
            code["mono8"] = cv2.COLOR_RGB2GRAY
            array = frame.rgb if code[spec.color] is None else cv2.cvtColor(frame.rgb, code[spec.color])
            color_msg = m.image(t, cframe, array, spec.color)
        queue.append((t + 0.005, color_topic, color_msg, color_type))
        for extra in [spec.extra_color] if spec.extra_color else []:
            queue.append((t + 0.006, extra, m.image(t, cframe, frame.rgb, "rgb8"), "sensor_msgs/msg/Image"))
        if spec.camera_info:
            model, d = spec.distortion or ("plumb_bob", None)
            info = m.camera_info(t, cframe, frame.intrinsics, model, d)
            queue.append((t + 0.005, names["color_info"], info, "sensor_msgs/msg/CameraInfo"))
        dframe_src = frame if spec.depth_frames is None else spec.depth_frames[i]
        td = t + spec.depth_offset
        dep = dframe_src.depth
        dname = names["depth_frame"]
        if spec.depth == "16UC1":
            depth_msg = m.image(td, dname, np.rint(dep * 1000).astype(np.uint16), "16UC1")
        elif spec.depth == "32FC1":
            depth_msg = m.image(td, dname, dep.astype(np.float32), "32FC1")
        else:
            original = "16UC1" if spec.depth == "cd16" else "32FC1"
            data = compressed_depth(dep, original)
            depth_msg = m.compressed(td, dname, data, f"{original}; compressedDepth png")
        queue.append((td + spec.depth_delay, depth_topic, depth_msg, depth_type))
        if spec.camera_info and "depth_info" in names:
            # depth aligned to color has the color camera's model (its pixel grid); a depth camera its own
            model, d = spec.distortion if spec.distortion and spec.depth_frames is None else ("plumb_bob", None)
            info = m.camera_info(td, dname, dframe_src.intrinsics, model, d)
            queue.append((td + spec.depth_delay, names["depth_info"], info, "sensor_msgs/msg/CameraInfo"))
        if spec.distractors:
            gray = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2GRAY)
            ir = m.image(t, "camera_infra1_optical_frame", gray, "mono8")
            queue.append((t + 0.004, "/camera/infra1/image_rect_raw", ir, "sensor_msgs/msg/Image"))
            queue.append((t + 0.001, "/camera/imu", m.imu(t), "sensor_msgs/msg/Imu"))
        if i >= spec.tf_from:
            world_optical = np.asarray(frame.pose, np.float64)
            if spec.poses == "tf":
                tr = m.transform(t, "map", "base_link", world_optical @ np.linalg.inv(chain))
                queue.append((t + 0.002, "/tf", m.tf([tr]), "tf2_msgs/msg/TFMessage"))
            elif spec.poses == "pose_stamped":
                msg = m.pose_stamped(t, "world", world_optical)
                queue.append((t + 0.002, "/orb_slam/camera_pose", msg, "geometry_msgs/msg/PoseStamped"))
            elif spec.poses == "pose_stamped_body":  # the body's pose; the camera hangs below it on /tf_static
                msg = m.pose_stamped(t, "world", world_optical @ np.linalg.inv(chain))
                queue.append((t + 0.002, "/robot/pose", msg, "geometry_msgs/msg/PoseStamped"))
            elif spec.poses == "odometry":
                msg = m.odometry(t, "odom", "base_link", world_optical @ np.linalg.inv(chain))
                queue.append((t + 0.002, "/odom", msg, "nav_msgs/msg/Odometry"))
            elif spec.poses == "transform_stamped":
                msg = m.transform(t, "odom", "base_link", world_optical @ np.linalg.inv(chain))
                queue.append((t + 0.002, "/vicon/base", msg, "geometry_msgs/msg/TransformStamped"))
    static = []
    if spec.poses in ("tf", "odometry", "transform_stamped", "pose_stamped_body"):
        static = [m.transform(spec.start, p, c, matrix(t, q)) for p, c, t, q in spec.chain]
    if spec.depth_static is not None:
        p, c, t, q = spec.depth_static
        static.append(m.transform(spec.start, p, c, matrix(t, q)))
    if static:
        queue.append((spec.start - 0.5, "/tf_static", m.tf(static), "tf2_msgs/msg/TFMessage"))
    queue.sort(key=lambda item: item[0])
    writer.open()
    connections: dict[str, Any] = {}
    try:
        for receive, topic, msg, msgtype in queue:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(connections[topic], int(round(receive * 1e9)), serialize(msg, msgtype))
    finally:
        writer.close()
    return path
