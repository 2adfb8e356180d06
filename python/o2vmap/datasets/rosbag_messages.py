"""Decoding the ROS messages an RGB-D bag holds: images, compressed images, compressedDepth, CameraInfo, poses.

Everything here works on messages deserialized by ``rosbags`` (its typestores name ROS 1 and ROS 2 types alike,
e.g. ``sensor_msgs/msg/Image``; ROS 1's ``CameraInfo`` spells its matrices ``K``/``D``, ROS 2's ``k``/``d``), except
:func:`header_of`, which reads a message's leading ``std_msgs/Header`` straight from the serialized bytes so that
indexing a bag never deserializes (copies) an image.

Supported encodings:

- color ``sensor_msgs/Image``: ``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``, ``mono8`` (and OpenCV's ``8UC1``/``8UC3``/
  ``8UC4``, read as mono / BGR / BGRA as ``cv_bridge`` does), ``mono16`` (scaled to 8 bits);
- color ``sensor_msgs/CompressedImage``: JPEG or PNG (``image_transport``'s ``compressed``; decoded by OpenCV);
- depth ``sensor_msgs/Image``: ``16UC1`` / ``mono16`` in millimetres (the REP 118 convention; another unit with
  ``depth_unit``), ``32FC1`` in metres (NaN, inf and values <= 0 mean no measurement);
- depth ``sensor_msgs/CompressedImage`` of ``compressed_depth_image_transport`` (format ``"16UC1; compressedDepth
  png"`` or ``"32FC1; compressedDepth png"``): a 12-byte header (format enum, two float32 quantisation parameters)
  then a 16-bit PNG; ``16UC1`` stores millimetres, ``32FC1`` stores the quantised inverse depth
  ``q = A / d + B``, decoded as ``d = A / (q - B)`` (``q = 0``: no measurement). The ``rvl`` codec is refused.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from o2vmap.datasets.errors import DatasetError
from o2vmap.geometry import Intrinsics

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF_MESSAGE_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")
"""ROS 2 / ROS 1 (tf2) and the old ROS 1 ``tf`` type of ``/tf`` and ``/tf_static``."""
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_COVARIANCE_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
TRANSFORM_STAMPED = "geometry_msgs/msg/TransformStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_TYPES = (POSE_STAMPED, POSE_COVARIANCE_STAMPED, TRANSFORM_STAMPED, ODOMETRY)
"""Message types a pose topic may have."""

COLOR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "8UC1", "8UC3", "8UC4")
"""``sensor_msgs/Image`` encodings read as color (mono16 is read as color only when chosen explicitly)."""
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
"""``sensor_msgs/Image`` encodings read as depth."""

_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8UC1": 1, "8UC3": 3, "8UC4": 4}
_TO_RGB = {
    "rgb8": None,
    "bgr8": cv2.COLOR_BGR2RGB,
    "8UC3": cv2.COLOR_BGR2RGB,
    "rgba8": cv2.COLOR_RGBA2RGB,
    "bgra8": cv2.COLOR_BGRA2RGB,
    "8UC4": cv2.COLOR_BGRA2RGB,
    "mono8": cv2.COLOR_GRAY2RGB,
    "8UC1": cv2.COLOR_GRAY2RGB,
}
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def header_of(raw: bytes | memoryview, ros2: bool) -> tuple[int, str]:
    """Stamp (ns) and ``frame_id`` of a serialized message whose first field is a ``std_msgs/Header``.

    ROS 1 serializes ``seq`` (uint32), ``stamp`` (uint32 sec, uint32 nsec), ``frame_id`` (uint32 length, bytes),
    little-endian; ROS 2 CDR has a 4-byte encapsulation header (byte 1: 1 = little-, 0 = big-endian), then ``stamp``
    (int32 sec, uint32 nanosec) and ``frame_id`` (uint32 length including a NUL, bytes).

    Args:
        raw: The serialized message (``Image``, ``CompressedImage``, ``CameraInfo``, ...).
        ros2: CDR (ROS 2) instead of ROS 1 serialization.

    Returns:
        ``(stamp in nanoseconds, frame_id)``.

    Raises:
        DatasetError: The bytes are too short to hold a header.

    Example:
        >>> raw = struct.pack("<III", 7, 12, 500) + struct.pack("<I", 3) + b"cam"
        >>> header_of(raw, ros2=False)
        (12000000500, 'cam')
    """
    data = bytes(raw[:4096]) if len(raw) > 4096 else bytes(raw)
    try:
        if ros2:
            endian = "<" if data[1] == 1 else ">"
            sec, nsec, length = struct.unpack_from(endian + "iII", data, 4)
            frame = data[16 : 16 + length].rstrip(b"\x00")
        else:
            sec, nsec, length = struct.unpack_from("<III", data, 4)
            frame = data[16 : 16 + length]
    except (struct.error, IndexError):
        raise DatasetError(f"message of {len(raw)} bytes is too short to hold a std_msgs/Header") from None
    return int(sec) * 1_000_000_000 + int(nsec), frame.decode("utf-8", "replace")


def stamp_ns(stamp: Any) -> int:
    """A ``builtin_interfaces/Time`` (``sec``, ``nanosec``) as integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def clean_frame(frame_id: str) -> str:
    """A TF frame id without the leading ``/`` that ROS 1 tf allowed (tf2 names frames without it)."""
    return frame_id.strip().lstrip("/")


def _image_rows(msg: Any, dtype: np.dtype, channels: int, where: str) -> np.ndarray:
    """The ``(H, W, channels)`` pixel array of a ``sensor_msgs/Image``, honouring ``step`` and ``is_bigendian``."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    itemsize = np.dtype(dtype).itemsize
    row = w * channels * itemsize
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if h <= 0 or w <= 0:
        raise DatasetError(f"{where}: image has size {w}x{h}")
    if step < row or data.size < step * (h - 1) + row:
        raise DatasetError(
            f"{where}: {msg.encoding} image of {w}x{h} needs rows of {row} bytes, got step {step} and"
            f" {data.size} bytes of data"
        )
    if data.size < step * h:
        data = np.concatenate([data, np.zeros(step * h - data.size, np.uint8)])
    rows = data[: step * h].reshape(h, step)[:, :row]
    order = ">" if int(msg.is_bigendian) else "<"
    typed = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(order) if itemsize > 1 else dtype)
    return typed.reshape(h, w, channels).astype(np.dtype(dtype).newbyteorder("="), copy=False)


def decode_color(msg: Any, msgtype: str, where: str) -> np.ndarray:
    """A color ``Image`` or ``CompressedImage`` as uint8 ``(H, W, 3)`` RGB.

    Args:
        msg: The deserialized message.
        msgtype: ``sensor_msgs/msg/Image`` or ``sensor_msgs/msg/CompressedImage``.
        where: Names the topic and stamp in errors.

    Returns:
        The RGB image.

    Raises:
        DatasetError: Unsupported encoding, corrupt data (the message names the encoding and what is supported).
    """
    if msgtype == COMPRESSED_IMAGE:
        fmt = str(msg.format)
        if "compresseddepth" in fmt.lower():
            raise DatasetError(f"{where}: a compressedDepth image ({fmt!r}) is depth, not color")
        image = cv2.imdecode(np.asarray(msg.data, np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise DatasetError(f"{where}: cannot decode the compressed image (format {fmt!r}; JPEG or PNG expected)")
        if image.dtype == np.uint16:
            image = (image >> 8).astype(np.uint8)
        if image.ndim == 2:
            return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
        code = cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB
        return np.ascontiguousarray(cv2.cvtColor(image, code))
    if msgtype != IMAGE:
        raise DatasetError(f"{where}: expected a sensor_msgs/Image or CompressedImage, got {msgtype}")
    encoding = str(msg.encoding)
    if encoding == "mono16":
        gray = _image_rows(msg, np.uint16, 1, where)[:, :, 0]
        return cv2.cvtColor((gray >> 8).astype(np.uint8), cv2.COLOR_GRAY2RGB)
    if encoding not in _CHANNELS:
        raise DatasetError(
            f"{where}: color encoding {encoding!r} is not supported (expected one of {', '.join(COLOR_ENCODINGS)},"
            " mono16, or a CompressedImage)"
        )
    pixels = _image_rows(msg, np.uint8, _CHANNELS[encoding], where)
    code = _TO_RGB[encoding]
    if code is None:
        return np.ascontiguousarray(pixels)
    return np.ascontiguousarray(cv2.cvtColor(pixels if pixels.shape[2] > 1 else pixels[:, :, 0], code))


def depth_kind(msg: Any, msgtype: str) -> str | None:
    """``"16UC1"``, ``"32FC1"``, ``"compressedDepth"`` (a depth message of that form) or None (not depth)."""
    if msgtype == IMAGE:
        encoding = str(msg.encoding)
        if encoding in ("16UC1", "mono16"):
            return "16UC1"
        if encoding == "32FC1":
            return "32FC1"
        return None
    if msgtype == COMPRESSED_IMAGE and "compresseddepth" in str(msg.format).lower():
        return "compressedDepth"
    return None


def decode_depth(msg: Any, msgtype: str, where: str, depth_unit: float = 1000.0) -> np.ndarray:
    """A depth ``Image`` or ``compressedDepth`` image as float32 metres, 0 = no measurement.

    Args:
        msg: The deserialized message.
        msgtype: ``sensor_msgs/msg/Image`` or ``sensor_msgs/msg/CompressedImage``.
        where: Names the topic and stamp in errors.
        depth_unit: Stored units per metre of 16-bit depth (1000: millimetres).

    Returns:
        float32 ``(H, W)`` metres.

    Raises:
        DatasetError: Not a depth encoding, the ``rvl`` codec, or corrupt data.
    """
    if msgtype == IMAGE:
        encoding = str(msg.encoding)
        if encoding in ("16UC1", "mono16"):
            raw = _image_rows(msg, np.uint16, 1, where)[:, :, 0]
            return raw.astype(np.float32) / np.float32(depth_unit)
        if encoding == "32FC1":
            depth = _image_rows(msg, np.float32, 1, where)[:, :, 0].astype(np.float32, copy=True)
            depth[~np.isfinite(depth) | (depth <= 0)] = 0.0
            return depth
        raise DatasetError(f"{where}: depth encoding {encoding!r} is not supported (expected 16UC1, mono16 or 32FC1)")
    if msgtype == COMPRESSED_IMAGE:
        return _decode_compressed_depth(msg, where, depth_unit)
    raise DatasetError(f"{where}: expected a sensor_msgs/Image or CompressedImage, got {msgtype}")


def _decode_compressed_depth(msg: Any, where: str, depth_unit: float) -> np.ndarray:
    fmt = str(msg.format)
    data = np.asarray(msg.data, np.uint8).tobytes()
    original = fmt.split(";")[0].strip()
    if "compresseddepth" not in fmt.lower():
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None or image.ndim != 2 or image.dtype != np.uint16:
            raise DatasetError(
                f"{where}: a compressed depth image must be compressedDepth or a 16-bit single-channel PNG, got"
                f" format {fmt!r}"
            )
        return image.astype(np.float32) / np.float32(depth_unit)
    if "rvl" in fmt.lower():
        raise DatasetError(f"{where}: the compressedDepth 'rvl' codec is not supported (format {fmt!r}); record png")
    start = data.find(_PNG_SIGNATURE, 0, 64)
    if start < 8:
        raise DatasetError(f"{where}: compressedDepth data ({fmt!r}) holds no PNG after its header")
    image = cv2.imdecode(np.frombuffer(data[start:], np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None or image.ndim != 2:
        raise DatasetError(f"{where}: cannot decode the compressedDepth PNG (format {fmt!r})")
    if original in ("16UC1", "mono16"):
        return image.astype(np.float32) / np.float32(depth_unit)
    if original != "32FC1":
        raise DatasetError(f"{where}: compressedDepth of {original!r} is not supported (expected 16UC1 or 32FC1)")
    quant_a, quant_b = struct.unpack_from("<ff", data, start - 8)
    inverse = image.astype(np.float32)
    valid = inverse > 0
    depth = np.zeros(inverse.shape, np.float32)
    depth[valid] = np.float32(quant_a) / (inverse[valid] - np.float32(quant_b))
    depth[~np.isfinite(depth) | (depth <= 0)] = 0.0
    return depth


@dataclass(frozen=True)
class CameraModel:
    """What a ``sensor_msgs/CameraInfo`` says about one camera."""

    intrinsics: Intrinsics
    """Pinhole intrinsics (from ``K``) of the ``width`` x ``height`` image."""
    distortion_model: str
    """``plumb_bob``, ``rational_polynomial``, ``equidistant``, ... (empty when not given)."""
    coefficients: tuple[float, ...]
    """The distortion coefficients ``D``."""
    frame_id: str
    """The camera's TF frame."""

    @property
    def distorted(self) -> bool:
        """Whether any distortion coefficient is non-zero."""
        return any(abs(c) > 0.0 for c in self.coefficients)


def camera_model(msg: Any, where: str) -> CameraModel:
    """Read a ``CameraInfo`` (ROS 1 ``K``/``D`` or ROS 2 ``k``/``d``).

    Raises:
        DatasetError: An uncalibrated (zero) ``K``, a zero size, or values that are not a camera.
    """
    k = np.asarray(getattr(msg, "k", getattr(msg, "K", None)), np.float64).reshape(-1)
    d = np.asarray(getattr(msg, "d", getattr(msg, "D", [])), np.float64).reshape(-1)
    width, height = int(msg.width), int(msg.height)
    if k.size != 9 or width <= 0 or height <= 0 or not k[0] > 0 or not k[4] > 0:
        raise DatasetError(
            f"{where}: CameraInfo is not calibrated (K = {k.tolist()}, size {width}x{height}); pass intrinsics="
        )
    try:
        intr = Intrinsics(width, height, k[0], k[4], k[2], k[5])
    except ValueError as exc:
        raise DatasetError(f"{where}: {exc}") from None
    return CameraModel(intr, str(msg.distortion_model), tuple(float(x) for x in d), clean_frame(msg.header.frame_id))


def transform_of(translation: Any, rotation: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(t (3,), q (4,) x y z w)`` of a ``geometry_msgs`` Vector3/Point and Quaternion."""
    t = np.array([translation.x, translation.y, translation.z], np.float64)
    q = np.array([rotation.x, rotation.y, rotation.z, rotation.w], np.float64)
    return t, q


def pose_sample(msg: Any, msgtype: str) -> tuple[int, str, str, np.ndarray, np.ndarray]:
    """One sample of a pose topic: ``(stamp ns, parent frame, child frame ('' when unnamed), t, q)``.

    ``PoseStamped`` and ``PoseWithCovarianceStamped`` name no child frame; ``TransformStamped`` and ``Odometry``
    name it in ``child_frame_id``.

    Raises:
        DatasetError: Not one of :data:`POSE_TYPES`.
    """
    parent = clean_frame(msg.header.frame_id)
    stamp = stamp_ns(msg.header.stamp)
    if msgtype == POSE_STAMPED:
        t, q = transform_of(msg.pose.position, msg.pose.orientation)
        return stamp, parent, "", t, q
    if msgtype in (POSE_COVARIANCE_STAMPED, ODOMETRY):
        t, q = transform_of(msg.pose.pose.position, msg.pose.pose.orientation)
        child = clean_frame(msg.child_frame_id) if msgtype == ODOMETRY else ""
        return stamp, parent, child, t, q
    if msgtype == TRANSFORM_STAMPED:
        t, q = transform_of(msg.transform.translation, msg.transform.rotation)
        return stamp, parent, clean_frame(msg.child_frame_id), t, q
    raise DatasetError(f"pose topics must be one of {', '.join(POSE_TYPES)}, got {msgtype}")
