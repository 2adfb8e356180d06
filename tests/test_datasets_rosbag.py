"""ROS bags as a dataset: bags written by rosbags' own writers from a simulated scene, read back frame by frame.

Every variant is checked against its source: poses to 1e-6, color exactly (JPEG: to its precision), depth exactly
(16UC1 to the millimetre it stores, 32FC1 bit for bit) or to the compressedDepth codec's quantisation.
"""

from __future__ import annotations

import logging
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags", reason="reading bags needs rosbags (pip install 'o2vmap[ros]')")
pytest.importorskip("pybullet", reason="the simulated scene needs pybullet (pip install 'o2vmap[sim]')")

from o2vmap.datasets import DatasetError, Frame, Intrinsics, RosbagDataset, detect_format, load  # noqa: E402
from o2vmap.datasets.rosbag import read_rosbag  # noqa: E402
from rosbag_fixtures import (  # noqa: E402
    AZURE,
    AZURE_CHAIN,
    REALSENSE,
    REALSENSE_RAW_DEPTH,
    BagSpec,
    compressed_depth_tolerance,
    matrix,
    quaternion,
    stamps,
    write_bag,
)

FRAMES, WIDTH, HEIGHT = 8, 64, 48


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    from o2vmap.datasets.sim import Simulator

    with Simulator("tabletop", 3, WIDTH, HEIGHT) as sim:
        return list(sim.frames(FRAMES))


def _bag(tmp_path: Path, frames: list[Frame], spec: BagSpec, name: str = "bag") -> Path:
    path = tmp_path / (name + (".bag" if spec.storage == "ros1" else ""))
    return write_bag(path, frames, spec)


def _expected_depth(src: np.ndarray, kind: str) -> np.ndarray:
    if kind in ("16UC1", "cd16"):  # stored as whole millimetres
        return np.rint(src * 1000).astype(np.uint16).astype(np.float32) / np.float32(1000)
    return src


def _check_depth(got: np.ndarray, src: np.ndarray, kind: str) -> None:
    if kind == "cd32":
        assert np.array_equal(got > 0, src > 0)
        assert np.all(np.abs(got.astype(np.float64) - src) <= compressed_depth_tolerance(src))
        assert np.abs(got - src).max() > 0  # a real quantisation happened (the check is not vacuous)
    else:
        assert got.dtype == np.float32 and np.array_equal(got, _expected_depth(src, kind))


def _check_color(got: np.ndarray, src: np.ndarray, kind: str) -> None:
    if kind == "jpeg":  # exactly the JPEG round trip of the source, which is close to it
        coded = cv2.imencode(".jpg", cv2.cvtColor(src, cv2.COLOR_RGB2BGR))[1]
        assert np.array_equal(got, cv2.cvtColor(cv2.imdecode(coded, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB))
        psnr = 10 * np.log10(255.0**2 / np.mean((got.astype(np.float64) - src) ** 2))
        assert psnr > 28, psnr
    elif kind == "mono8":
        gray = cv2.cvtColor(src, cv2.COLOR_RGB2GRAY)
        assert np.array_equal(got, np.repeat(gray[:, :, None], 3, axis=2))
    else:
        assert np.array_equal(got, src)


VARIANTS = [
    ("ros1", "rgb8", "16UC1", "tf"),
    ("ros1", "bgra8", "cd32", "odometry"),
    ("sqlite3", "jpeg", "32FC1", "pose_stamped"),
    ("sqlite3", "rgba8", "16UC1", "tf"),
    ("mcap", "png", "cd16", "odometry"),
    ("mcap", "bgr8", "cd32", "transform_stamped"),
    ("mcap", "mono8", "32FC1", "tf"),
]


@pytest.mark.parametrize(("storage", "color", "depth", "poses"), VARIANTS)
def test_every_frame_and_pose_reads_back(
    tmp_path: Path, frames: list[Frame], storage: str, color: str, depth: str, poses: str
) -> None:
    spec = BagSpec(storage=storage, color=color, depth=depth, poses=poses, distractors=True)
    bag = _bag(tmp_path, frames, spec)
    assert detect_format(bag) == "rosbag"
    ds = load(bag)
    assert isinstance(ds, RosbagDataset) and ds.format == "rosbag" and len(ds) == FRAMES and not ds.skipped
    assert ds.intrinsics == frames[0].intrinsics
    assert ds.topics["color"].startswith(REALSENSE["color"])
    assert ds.topics["depth"].startswith(REALSENSE["depth"])
    source = np.stack([f.pose for f in frames])
    assert np.abs(ds.poses - source).max() < 1e-6  # poses without reading any image
    np.testing.assert_allclose(ds.timestamps, stamps(spec, FRAMES), atol=1e-6)
    assert ds.indices.tolist() == list(range(FRAMES))
    for got in ds:
        src = frames[got.index]
        assert np.abs(got.pose - src.pose).max() < 1e-6
        _check_color(got.rgb, src.rgb, color)
        _check_depth(got.depth, src.depth, depth)


def test_azure_kinect_names_and_its_rgb_to_depth_stream(tmp_path: Path, frames: list[Frame]) -> None:
    spec = BagSpec(
        storage="ros1", color="bgra8", names=dict(AZURE), chain=list(AZURE_CHAIN), extra_color="/rgb_to_depth/image_raw"
    )
    ds = load(_bag(tmp_path, frames, spec))
    assert ds.topics["color"] == "/rgb/image_raw" and ds.topics["depth"] == "/depth_to_rgb/image_raw"
    assert np.abs(ds.poses - np.stack([f.pose for f in frames])).max() < 1e-6
    assert np.array_equal(ds[3].rgb, frames[3].rgb)


def test_two_color_topics_fail_with_one_line_listing_both(tmp_path: Path, frames: list[Frame]) -> None:
    bag = _bag(tmp_path, frames, BagSpec(storage="mcap", extra_color="/camera2/color/image_raw"))
    with pytest.raises(DatasetError) as info:
        load(bag)
    message = str(info.value)
    assert "\n" not in message
    assert "/camera/color/image_raw" in message and "/camera2/color/image_raw" in message
    assert "--color-topic" in message and "--pose-topic" in message
    with pytest.raises(DatasetError, match="several CameraInfo topics could describe /camera2"):
        load(bag, color_topic="/camera2/color/image_raw")  # it has no camera_info beside it: which is its?
    ds = load(bag, color_topic="/camera2/color/image_raw", camera_info_topic="/camera/color/camera_info")
    assert ds.topics["color"] == "/camera2/color/image_raw" and len(ds) == FRAMES
    with pytest.raises(DatasetError, match="is not a topic of this bag"):
        load(bag, color_topic="/nope")
    with pytest.raises(DatasetError, match="not a color image"):
        load(bag, color_topic="/tf")


def test_frames_outside_the_tf_range_are_skipped_and_counted(
    tmp_path: Path, frames: list[Frame], caplog: pytest.LogCaptureFixture
) -> None:
    bag = _bag(tmp_path, frames, BagSpec(storage="ros1", tf_from=3))
    with caplog.at_level(logging.INFO, logger="o2vmap"):
        ds = load(bag)
    assert ds.indices.tolist() == list(range(3, FRAMES))
    assert np.abs(ds.poses - np.stack([f.pose for f in frames[3:]])).max() < 1e-6
    assert len(ds.skipped) == 3 and all("outside the buffer's range" in s.reason for s in ds.skipped)
    assert any("3 without a pose inside the TF buffer's range" in r.getMessage() for r in caplog.records)
    assert "3 without a pose" in ds.report()


def test_depth_outside_the_sync_tolerance_is_skipped(tmp_path: Path, frames: list[Frame]) -> None:
    bag = _bag(tmp_path, frames, BagSpec(storage="sqlite3", depth_offset=0.012))
    assert len(load(bag)) == FRAMES  # 12 ms < 20 ms
    with pytest.raises(DatasetError, match="8 without depth within 0.01 s"):
        load(bag, sync_tolerance=0.01)
    with pytest.raises(ValueError, match="sync_tolerance"):
        load(bag, sync_tolerance=-1)


def test_unregistered_depth_is_registered_through_camera_info_and_tf(tmp_path: Path, frames: list[Frame]) -> None:
    from o2vmap.datasets.depth_registration import register_depth
    from o2vmap.datasets.sim import Simulator

    # a depth camera of lower resolution, 2.5 cm beside the color camera and turned by 3 degrees
    color_from_depth = matrix((0.025, 0.004, -0.002), quaternion(_rotation_y(np.radians(3.0))))
    with Simulator("tabletop", 3, 48, 36) as sim:
        depth_frames = [sim.render(f.pose @ color_from_depth, f.index, f.timestamp) for f in frames]
    link_from_color = matrix((0.0, 0.015, 0.0), (0.0, 0.0, 0.0, 1.0)) @ matrix((0, 0, 0), (-0.5, 0.5, -0.5, 0.5))
    link_from_depth = link_from_color @ color_from_depth
    names = {**REALSENSE, **REALSENSE_RAW_DEPTH}
    spec = BagSpec(
        storage="sqlite3",
        names=names,
        depth="32FC1",
        depth_frames=depth_frames,
        depth_static=("camera_link", "camera_depth_optical_frame", link_from_depth[:3, 3], quaternion(link_from_depth)),
    )
    ds = load(_bag(tmp_path, frames, spec))
    assert ds.topics["depth_camera_info"] == "/camera/depth/camera_info"
    assert np.abs(ds.poses - np.stack([f.pose for f in frames])).max() < 1e-6
    errors, unregistered = [], []
    for got in ds:
        d = depth_frames[got.index]
        # the reader used the depth camera's CameraInfo and the TF between the cameras, to float precision
        expected = register_depth(d.depth, d.intrinsics, frames[0].intrinsics, color_from_depth)
        assert np.array_equal(got.depth > 0, expected > 0)
        assert np.abs(got.depth - expected).max() < 1e-5
        truth = frames[got.index].depth
        both = (got.depth > 0) & (truth > 0)
        assert both.sum() > 0.85 * (truth > 0).sum()
        errors.append(np.median(np.abs(got.depth - truth)[both]))
        # the same depth resized without registration agrees less with the color camera's truth
        naive = cv2.resize(d.depth, (WIDTH, HEIGHT), interpolation=cv2.INTER_NEAREST)
        unregistered.append(np.median(np.abs(naive - truth)[(naive > 0) & (truth > 0)]))
    assert np.mean(errors) < 0.03 and np.mean(errors) < 0.7 * np.mean(unregistered), (errors, unregistered)
    # without the transform between the cameras the reader refuses instead of guessing
    spec.depth_static = None
    with pytest.raises(DatasetError, match="not registered to the color camera"):
        load(_bag(tmp_path, frames, spec, "no_tf"))


def _rotation_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def test_plumb_bob_distortion_is_undistorted_and_fisheye_refused(tmp_path: Path, frames: list[Frame]) -> None:
    k = frames[0].intrinsics
    coeffs = [-0.25, 0.05, 0.002, -0.002, 0.0]
    # smooth images, so that the comparison measures geometry rather than resampling blur of a fine texture
    smooth = [cv2.GaussianBlur(f.rgb, (5, 5), 0) for f in frames]
    kmat = k.matrix()
    # a distorted camera's pixel (u, v) sees the undistorted pixel undistortPoints((u, v))
    grid = np.stack(np.meshgrid(np.arange(k.width), np.arange(k.height)), -1).reshape(-1, 1, 2).astype(np.float64)
    ideal = cv2.undistortPoints(grid, kmat, np.array(coeffs), P=kmat).reshape(k.height, k.width, 2).astype(np.float32)
    distorted = []
    for f, rgb_smooth in zip(frames, smooth, strict=True):
        rgb = cv2.remap(rgb_smooth, ideal[..., 0], ideal[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        depth = cv2.remap(f.depth, ideal[..., 0], ideal[..., 1], cv2.INTER_NEAREST)
        distorted.append(Frame(rgb, depth, f.pose, f.intrinsics, f.index, f.timestamp))
    ds = load(_bag(tmp_path, distorted, BagSpec(storage="mcap", depth="32FC1", distortion=("plumb_bob", coeffs))))
    inner = (slice(6, -6), slice(6, -6))
    for got in ds:
        src, rgb = frames[got.index], smooth[got.index]
        before = np.abs(distorted[got.index].rgb.astype(float) - rgb)[inner].mean()
        after = np.abs(got.rgb.astype(float) - rgb)[inner].mean()
        assert after < 0.35 * before, (before, after)
        depth_before = np.mean(np.abs(distorted[got.index].depth - src.depth)[inner])
        depth_after = np.mean(np.abs(got.depth - src.depth)[inner])
        assert depth_after < 0.5 * depth_before, (depth_before, depth_after)
    bag = _bag(tmp_path, frames, BagSpec(storage="mcap", distortion=("equidistant", [0.1, 0.01, 0.0, 0.0])), "fish")
    with pytest.raises(DatasetError, match="equidistant"):
        load(bag)


def test_missing_camera_info_and_missing_poses_are_clear_errors(tmp_path: Path, frames: list[Frame]) -> None:
    bag = _bag(tmp_path, frames, BagSpec(storage="ros1", camera_info=False))
    with pytest.raises(DatasetError, match="no sensor_msgs/CameraInfo.*--camera-info-topic"):
        load(bag)
    ds = load(bag, intrinsics=frames[0].intrinsics)
    assert len(ds) == FRAMES and np.array_equal(ds[0].rgb, frames[0].rgb)
    bag = _bag(tmp_path, frames, BagSpec(storage="mcap", poses="none"), "noposes")
    with pytest.raises(DatasetError, match="no poses for the camera frame.*--pose-topic"):
        load(bag)


def test_pose_topic_needs_a_link_to_the_camera(tmp_path: Path, frames: list[Frame]) -> None:
    # odometry of base_link without the static camera-to-body TF: the reader says what to pass
    spec = BagSpec(storage="sqlite3", poses="odometry", chain=[])
    spec.chain = []
    bag = _bag(tmp_path, frames, spec)
    with pytest.raises(DatasetError, match="--camera-frame base_link"):
        load(bag)
    ds = load(bag, camera_frame="base_link")  # the user says: these are the camera's own poses
    assert len(ds) == FRAMES and np.abs(ds.poses - np.stack([f.pose for f in frames])).max() < 1e-6


def test_pose_stamped_of_the_body_with_pose_frame(tmp_path: Path, frames: list[Frame]) -> None:
    bag = _bag(tmp_path, frames, BagSpec(storage="mcap", poses="pose_stamped_body"))
    source = np.stack([f.pose for f in frames])
    ds = load(bag, pose_frame="base_link")  # PoseStamped names no frame: the user says whose poses these are
    assert np.abs(ds.poses - source).max() < 1e-6 and "base_link" in ds.topics["poses"]
    assert np.abs(load(bag).poses - source).max() > 0.1  # by default a PoseStamped is the camera's own pose


def test_random_access_slices_and_pickling_match_streaming(tmp_path: Path, frames: list[Frame]) -> None:
    ds = read_rosbag(_bag(tmp_path, frames, BagSpec(storage="ros1", depth="cd16")), lookahead=2)
    sequential = []
    for f in ds:
        assert len(ds._cursor.buffer) <= 2 * ds.lookahead  # the cursor keeps at most the next frames' messages
        sequential.append(f)
    for i in [5, 2, 7, 0, 0, 6, 1]:  # backwards and forwards: the cursor restarts where needed
        assert np.array_equal(ds[i].rgb, sequential[i].rgb) and np.array_equal(ds[i].depth, sequential[i].depth)
    view = ds[2:7:2]
    assert isinstance(view, RosbagDataset) and view.indices.tolist() == [2, 4, 6]
    assert np.array_equal(view[1].depth, sequential[4].depth) and np.array_equal(ds[-1].rgb, sequential[-1].rgb)
    clone = pickle.loads(pickle.dumps(view))
    assert np.array_equal(clone[2].rgb, sequential[6].rgb)
    ds.close()
    assert np.array_equal(ds[3].rgb, sequential[3].rgb)  # reopens
    with pytest.raises(IndexError):
        ds[FRAMES]


def test_reader_options_are_checked(tmp_path: Path, frames: list[Frame]) -> None:
    bag = _bag(tmp_path, frames, BagSpec(storage="ros1"))
    with pytest.raises(ValueError, match="takes no option colour_topic"):
        load(bag, colour_topic="/camera/color/image_raw")
    with pytest.raises(DatasetError, match="pose-topic '/tf' is a tf2_msgs/msg/TFMessage topic"):
        load(bag, pose_topic="/tf")
    ds = load(bag, world_frame="base_link")  # poses of the camera in another frame of the tree
    expected = np.linalg.inv(_base_poses(frames)) @ np.stack([f.pose for f in frames])
    assert np.abs(ds.poses - expected).max() < 1e-6
    with pytest.raises(FileNotFoundError):
        load(tmp_path / "missing.bag")
    broken = tmp_path / "broken.bag"
    broken.write_bytes(b"#ROSBAG V2.0\nnot really")
    with pytest.raises(DatasetError, match="cannot read the bag"):
        load(broken)


def _base_poses(frames: list[Frame]) -> np.ndarray:
    from rosbag_fixtures import base_from_optical

    chain = base_from_optical()
    return np.stack([f.pose @ np.linalg.inv(chain) for f in frames])


def test_intrinsics_option_type_is_checked(tmp_path: Path, frames: list[Frame]) -> None:
    bag = _bag(tmp_path, frames, BagSpec(storage="mcap", camera_info=False))
    with pytest.raises(TypeError, match="intrinsics"):
        load(bag, intrinsics=(1, 2, 3))
    wrong = Intrinsics(32, 24, 20.0, 20.0, 15.5, 11.5)
    with pytest.raises(DatasetError, match="64x48 but the intrinsics describe 32x24"):
        load(bag, intrinsics=wrong)
