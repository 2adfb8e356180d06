"""The pieces of the bag reader on their own: TF buffer and slerp, header parsing, decoders, depth registration
(against a plain per-pixel reference), distortion checks, time pairing, topic choice."""

from __future__ import annotations

import struct
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from o2vmap.datasets.depth_registration import MAX_FOOTPRINT, register_depth
from o2vmap.datasets.distortion import check_distortion
from o2vmap.datasets.errors import DatasetError
from o2vmap.datasets.rosbag_messages import decode_color, decode_depth, header_of
from o2vmap.datasets.rosbag_sync import pair_nearest
from o2vmap.datasets.rosbag_tf import TransformBuffer, quaternion_matrices, rigid_inverse, slerp
from o2vmap.datasets.rosbag_topics import choose_color, choose_depth, classify, find_camera_info, image_namespace
from o2vmap.geometry import Intrinsics

S = 1_000_000_000


def _qz(angle: float) -> np.ndarray:
    return np.array([0.0, 0.0, np.sin(angle / 2), np.cos(angle / 2)])


def _rz(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _t(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rotation, translation
    return m


def test_slerp_turns_at_a_constant_rate() -> None:
    a0, a1 = np.radians(10.0), np.radians(130.0)
    alpha = np.array([0.0, 0.25, 0.5, 1.0])
    q = slerp(np.tile(_qz(a0), (4, 1)), np.tile(-_qz(a1), (4, 1)), alpha)  # -q is the same rotation
    for m, a in zip(quaternion_matrices(q), alpha, strict=True):
        np.testing.assert_allclose(m, _rz(a0 + a * (a1 - a0)), atol=1e-12)


def _buffer() -> TransformBuffer:
    tf = TransformBuffer()
    tf.add("map", "odom", 0, np.array([1.0, 0, 0]), _qz(0.0), True, "/tf_static")
    for k, angle in enumerate((0.0, 0.4, 1.2)):
        tf.add("odom", "base", k * S, np.array([k, 2.0 * k, 0.0]), _qz(angle), False, "/tf")
    tf.add("base", "cam", 0, np.array([0.0, 0.0, 0.5]), _qz(np.pi / 2), True, "/tf_static")
    tf.add("base", "lidar", 0, np.array([0.2, 0.0, 0.3]), _qz(0.0), True, "/tf_static")
    return tf


def test_lookup_interpolates_composes_and_refuses_outside_the_range() -> None:
    tf = _buffer()
    stamps = np.array([S // 2, S, 2 * S, 2 * S + 1, -1], np.int64)
    got = tf.lookup("map", "cam", stamps)
    assert got.valid.tolist() == [True, True, True, False, False]
    assert "outside the buffer's range" in got.reasons[3] and got.reasons[0] == ""
    base_cam = _t(_rz(np.pi / 2), np.array([0, 0, 0.5]))
    for i, (angle, trans) in enumerate([(0.2, [1.5, 1.0, 0]), (0.4, [2.0, 2.0, 0]), (1.2, [3.0, 4.0, 0])]):
        np.testing.assert_allclose(got.matrices[i], _t(_rz(angle), np.array(trans)) @ base_cam, atol=1e-12)
    # the other direction is the inverse; a branch to a sibling goes through their common parent
    back = tf.lookup("cam", "map", stamps[:3])
    np.testing.assert_allclose(back.matrices, rigid_inverse(got.matrices[:3]), atol=1e-12)
    sibling = tf.lookup("lidar", "cam", stamps[:1])
    expected = np.linalg.inv(_t(np.eye(3), np.array([0.2, 0, 0.3]))) @ base_cam
    np.testing.assert_allclose(sibling.matrices[0], expected, atol=1e-12)
    assert tf.root_of("cam") == "map" and tf.chain("cam", "nowhere") is None
    with pytest.raises(DatasetError, match="no TF chain"):
        tf.lookup("map", "nowhere", stamps)


def test_max_gap_refuses_interpolating_across_a_hole() -> None:
    tf = TransformBuffer()
    for stamp in (0, S, 5 * S):
        tf.add("w", "c", stamp, np.zeros(3), _qz(0.0), False, "/tf")
    got = tf.lookup("w", "c", np.array([S // 2, 3 * S, 5 * S]), max_gap=2.0)
    assert got.valid.tolist() == [True, False, True] and "within 2 s" in got.reasons[1]


def test_a_frame_with_two_parents_keeps_the_moving_one() -> None:
    tf = TransformBuffer()
    tf.add("a", "c", 0, np.zeros(3), _qz(0.0), True, "/tf_static")
    tf.add("b", "c", 0, np.ones(3), _qz(0.0), False, "/tf")
    assert tf.edges["c"].parent == "b" and any("two parents" in n for n in tf.notes)


def test_header_is_parsed_from_the_bytes_as_rosbags_deserializes_it() -> None:
    from rosbags.typesys import Stores, get_typestore

    for store_name, ros2 in ((Stores.ROS1_NOETIC, False), (Stores.ROS2_HUMBLE, True)):
        store = get_typestore(store_name)
        t = store.types
        stamp = t["builtin_interfaces/msg/Time"](sec=1_700_000_123, nanosec=456_789_012)
        header = t["std_msgs/msg/Header"](**({"seq": 9} if not ros2 else {}), stamp=stamp, frame_id="cam_optical")
        data = np.arange(12, dtype=np.uint8)
        msg = t["sensor_msgs/msg/Image"](
            header=header, height=2, width=2, encoding="rgb8", is_bigendian=0, step=6, data=data
        )
        variants = [store.serialize_ros1(msg, "sensor_msgs/msg/Image")] if not ros2 else []
        if ros2:
            variants = [store.serialize_cdr(msg, "sensor_msgs/msg/Image", little_endian=e) for e in (True, False)]
        for raw in variants:
            assert header_of(raw, ros2) == (1_700_000_123_456_789_012, "cam_optical")
    with pytest.raises(DatasetError, match="too short"):
        header_of(b"\x00\x01", ros2=True)


def _image(h: int, w: int, encoding: str, rows: np.ndarray, big: bool = False) -> SimpleNamespace:
    return SimpleNamespace(
        height=h, width=w, encoding=encoding, step=rows.shape[1], is_bigendian=int(big), data=rows.reshape(-1)
    )


def test_decoders_honour_step_endianness_and_invalid_depth() -> None:
    rgb = np.random.default_rng(0).integers(0, 255, (3, 4, 3), dtype=np.uint8)
    padded = np.zeros((3, 4 * 3 + 4), np.uint8)  # rows padded to 16 bytes
    padded[:, :12] = rgb.reshape(3, 12)
    assert np.array_equal(decode_color(_image(3, 4, "rgb8", padded), "sensor_msgs/msg/Image", "t"), rgb)
    bgr = np.ascontiguousarray(rgb[:, :, ::-1]).reshape(3, 12)
    assert np.array_equal(decode_color(_image(3, 4, "bgr8", bgr), "sensor_msgs/msg/Image", "t"), rgb)
    mm = np.array([[0, 1000, 65535]], np.uint16)
    big = np.frombuffer(mm.astype(">u2").tobytes(), np.uint8).reshape(1, 6)
    depth = decode_depth(_image(1, 3, "16UC1", big, big=True), "sensor_msgs/msg/Image", "t")
    assert depth.tolist() == [[0.0, 1.0, np.float32(65.535)]]
    floats = np.array([[1.5, np.nan, np.inf, -2.0]], np.float32)
    depth = decode_depth(_image(1, 4, "32FC1", floats.view(np.uint8)), "sensor_msgs/msg/Image", "t")
    assert depth.tolist() == [[1.5, 0.0, 0.0, 0.0]]
    with pytest.raises(DatasetError, match="color encoding 'yuv422' is not supported.*rgb8"):
        decode_color(_image(1, 2, "yuv422", np.zeros((1, 4), np.uint8)), "sensor_msgs/msg/Image", "t")
    with pytest.raises(DatasetError, match="needs rows of 12 bytes"):
        decode_color(_image(3, 4, "rgb8", np.zeros((3, 8), np.uint8)), "sensor_msgs/msg/Image", "t")
    rvl = SimpleNamespace(format="16UC1; compressedDepth rvl", data=np.zeros(20, np.uint8))
    with pytest.raises(DatasetError, match="rvl"):
        decode_depth(rvl, "sensor_msgs/msg/CompressedImage", "t")
    png = SimpleNamespace(format="16UC1; compressedDepth png", data=np.frombuffer(b"\x00" * 12, np.uint8))
    with pytest.raises(DatasetError, match="holds no PNG"):
        decode_depth(png, "sensor_msgs/msg/CompressedImage", "t")


def test_compressed_depth_decodes_both_originals() -> None:
    depth = np.array([[0.0, 0.5, 1.234, 3.0]], np.float32)
    png16 = cv2.imencode(".png", np.rint(depth * 1000).astype(np.uint16))[1].tobytes()
    msg = SimpleNamespace(
        format="16UC1; compressedDepth png", data=np.frombuffer(struct.pack("<iff", 0, 0, 0) + png16, np.uint8)
    )
    assert np.array_equal(decode_depth(msg, "sensor_msgs/msg/CompressedImage", "t"), depth)
    a, b = 100.0 * 101.0, 1.0 - 100.0 * 101.0 / 10.0
    inverse = np.zeros(depth.shape, np.uint16)
    inverse[depth > 0] = np.rint(a / depth[depth > 0] + b)
    payload = struct.pack("<iff", 0, a, b) + cv2.imencode(".png", inverse)[1].tobytes()
    msg = SimpleNamespace(format="32FC1; compressedDepth png", data=np.frombuffer(payload, np.uint8))
    got = decode_depth(msg, "sensor_msgs/msg/CompressedImage", "t")
    assert got[0, 0] == 0.0 and np.all(np.abs(got[0, 1:] - depth[0, 1:]) <= 0.5 * depth[0, 1:] ** 2 / a + 1e-6)


def _reference_registration(depth: np.ndarray, kd: Intrinsics, kc: Intrinsics, m: np.ndarray) -> np.ndarray:
    """A plain per-pixel loop of the same splatting rule (box of the 4 projected pixel corners, z-buffer)."""
    out = np.zeros((kc.height, kc.width), np.float64)

    def project(u: float, v: float, z: float) -> tuple[float, float, float]:
        x, y = (u - kd.cx) / kd.fx * z, (v - kd.cy) / kd.fy * z
        px = m[0, 0] * x + m[0, 1] * y + m[0, 2] * z + m[0, 3]
        py = m[1, 0] * x + m[1, 1] * y + m[1, 2] * z + m[1, 3]
        pz = m[2, 0] * x + m[2, 1] * y + m[2, 2] * z + m[2, 3]
        return kc.fx * px / pz + kc.cx, kc.fy * py / pz + kc.cy, pz

    for v in range(kd.height):
        for u in range(kd.width):
            z = float(depth[v, u])
            if not z > 0:
                continue
            xs, ys = [], []
            for du, dv in ((-0.5, -0.5), (0.5, -0.5), (-0.5, 0.5), (0.5, 0.5)):
                x, y, _ = project(u + du, v + dv, z)
                xs.append(x)
                ys.append(y)
            cx, cy, zc = project(u, v, z)
            j0, j1 = int(np.ceil(min(xs))), int(np.floor(max(xs)))
            i0, i1 = int(np.ceil(min(ys))), int(np.floor(max(ys)))
            if j1 < j0:
                j0 = j1 = int(np.rint(cx))
            if i1 < i0:
                i0 = i1 = int(np.rint(cy))
            for i in range(i0, i0 + min(i1 - i0 + 1, MAX_FOOTPRINT)):
                for j in range(j0, j0 + min(j1 - j0 + 1, MAX_FOOTPRINT)):
                    if 0 <= i < kc.height and 0 <= j < kc.width and (out[i, j] == 0 or zc < out[i, j]):
                        out[i, j] = zc
    return out.astype(np.float32)


def test_register_depth_matches_the_plain_reference() -> None:
    rng = np.random.default_rng(1)
    kd = Intrinsics(24, 18, 20.0, 21.0, 11.2, 8.7)
    kc = Intrinsics(40, 30, 36.0, 35.0, 19.6, 14.1)
    depth = rng.uniform(0.5, 3.0, (18, 24)).astype(np.float32)
    depth[rng.random((18, 24)) < 0.1] = 0.0
    m = _t(_rz(0.05) @ np.array([[1, 0, 0], [0, np.cos(0.04), -np.sin(0.04)], [0, np.sin(0.04), np.cos(0.04)]]),
           np.array([0.03, -0.01, 0.02]))  # fmt: skip
    got = register_depth(depth, kd, kc, m)
    expected = _reference_registration(depth, kd, kc, m)
    # the product back-projects through o2vmap.geometry in float32: a footprint edge may round the other way
    assert np.mean((got > 0) != (expected > 0)) < 0.005
    both = (got > 0) & (expected > 0)
    assert np.mean(np.abs(got[both] - expected[both]) < 1e-5) > 0.99
    assert (got > 0).mean() > 0.6


def test_register_depth_of_a_plane_is_the_plane_seen_from_the_color_camera() -> None:
    kd = Intrinsics(32, 24, 28.0, 28.0, 15.5, 11.5)
    kc = Intrinsics(64, 48, 60.0, 60.0, 31.5, 23.5)
    angle = np.radians(4.0)
    m = _t(np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]),
           np.array([0.05, 0.0, 0.0]))  # fmt: skip
    depth = np.full((24, 32), 2.0, np.float32)  # the plane z = 2 of the depth camera
    got = register_depth(depth, kd, kc, m)
    # the plane in the color camera: normal n = R e_z, n . X = 2 + n . t; depth along each color ray
    normal, offset = m[:3, :3] @ np.array([0, 0, 1.0]), 2.0 + (m[:3, :3] @ np.array([0, 0, 1.0])) @ m[:3, 3]
    u, v = np.meshgrid(np.arange(64), np.arange(48))
    rays = np.stack([(u - kc.cx) / kc.fx, (v - kc.cy) / kc.fy, np.ones_like(u, float)], -1)
    truth = offset / (rays @ normal)
    hit = got > 0
    assert hit[8:-8, 8:-8].all()  # no holes inside, though the color camera has twice the resolution
    assert np.abs(got[hit] - truth[hit]).max() < 0.01


def test_distortion_checks() -> None:
    assert check_distortion("plumb_bob", (0.0, 0.0, 0.0, 0.0, 0.0), "cam") is None
    assert check_distortion("", (0.1, 0.0, 0.0, 0.0), "cam") == (0.1, 0.0, 0.0, 0.0, 0.0)
    assert len(check_distortion("rational_polynomial", (0.1,) * 8, "cam") or ()) == 8
    with pytest.raises(DatasetError, match="'equidistant'.*not supported"):
        check_distortion("equidistant", (0.1, 0.0, 0.0, 0.0), "cam")
    with pytest.raises(DatasetError, match="takes 5 coefficients"):
        check_distortion("plumb_bob", (0.1, 0, 0, 0, 0, 0.3), "cam")


def test_pair_nearest_within_the_tolerance() -> None:
    color = np.array([0, 33, 66, 100], np.int64) * 1_000_000
    depth = np.array([70, 2, 40], np.int64) * 1_000_000  # unsorted
    pos, dt = pair_nearest(color, depth, 0.02)
    assert pos.tolist() == [1, 2, 0, -1]
    assert np.allclose(dt, [0.002, 0.007, 0.004, 0.030])
    pos, _ = pair_nearest(color, depth, 0.005)
    assert pos.tolist() == [1, -1, 0, -1]


def test_topic_choice() -> None:
    types = {
        "/cam/color/image_raw": "sensor_msgs/msg/Image",
        "/cam/infra1/image_rect_raw": "sensor_msgs/msg/Image",
        "/cam/depth/image_rect_raw": "sensor_msgs/msg/Image",
        "/cam/aligned_depth_to_color/image_raw": "sensor_msgs/msg/Image",
        "/cam/color/camera_info": "sensor_msgs/msg/CameraInfo",
        "/cam/depth/camera_info": "sensor_msgs/msg/CameraInfo",
        "/tf": "tf2_msgs/msg/TFMessage",
    }
    formats = {
        "/cam/color/image_raw": ("rgb8", False),
        "/cam/infra1/image_rect_raw": ("mono8", False),
        "/cam/depth/image_rect_raw": ("16UC1", True),
        "/cam/aligned_depth_to_color/image_raw": ("16UC1", True),
    }
    topics = classify(types, formats)
    color = choose_color("b", topics, None)
    assert color == "/cam/color/image_raw"
    assert choose_depth("b", topics, None, color) == "/cam/aligned_depth_to_color/image_raw"
    assert find_camera_info("b", topics, color, None, "--camera-info-topic") == "/cam/color/camera_info"
    depth_info = find_camera_info(
        "b", topics, "/cam/depth/image_rect_raw", None, "--depth-camera-info-topic", ("/cam/color/camera_info",)
    )
    assert depth_info == "/cam/depth/camera_info"
    assert image_namespace("/cam/color/image_raw/compressed") == "/cam/color"
    topics.depth["/other/depth"] = "32FC1"
    assert choose_depth("b", topics, None, color) == "/cam/aligned_depth_to_color/image_raw"  # nearer namespace
    del topics.depth["/cam/aligned_depth_to_color/image_raw"]
    topics.depth["/cam/depth2/image_rect_raw"] = "16UC1"
    with pytest.raises(DatasetError, match="several depth image topics"):
        choose_depth("b", topics, None, color)
