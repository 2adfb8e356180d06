"""The 7-Scenes, Replica, TUM and ScanNet readers on small folders written here, and on the shared data."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from o2vmap.datasets import DatasetError, Intrinsics, detect_format, load
from o2vmap.datasets.poses import quaternion_pose

W, H = 32, 24


def _pose(i: int) -> np.ndarray:
    return quaternion_pose(np.array([0.1 * i, 0.0, 1.0]), np.array([0.0, np.sin(0.05 * i), 0.0, np.cos(0.05 * i)]))


def _write_pair(color: Path, depth: Path, raw_depth: np.ndarray, size: tuple[int, int] = (W, H)) -> None:
    rgb = np.zeros((size[1], size[0], 3), np.uint8)
    rgb[..., 2] = 200  # red in RGB order: stored BGR by cv2
    color.parent.mkdir(parents=True, exist_ok=True)
    depth.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(color), rgb)
    assert cv2.imwrite(str(depth), raw_depth.astype(np.uint16))


def _pose_text(m: np.ndarray) -> str:
    return "\n".join(" ".join(f"{v:.10g}" for v in row) for row in m) + "\n"


# ---------------------------------------------------------------- 7-Scenes


def _sevenscenes(root: Path, n: int = 4) -> Path:
    root.mkdir(parents=True)
    (root / "camera-intrinsics.txt").write_text("30 0 16\n0 30 12\n0 0 1\n")
    for i in range(n):
        raw = np.full((H, W), 1500, np.uint16)
        raw[0, 0] = 65535
        raw[0, 1] = 0
        _write_pair(root / f"frame-{i:06d}.color.jpg", root / f"frame-{i:06d}.depth.png", raw)
        (root / f"frame-{i:06d}.pose.txt").write_text(_pose_text(_pose(i)))
    return root


def test_sevenscenes_synthetic(tmp_path: Path) -> None:
    root = _sevenscenes(tmp_path / "kitchen")
    ds = load(root)
    assert ds.format == "sevenscenes" and len(ds) == 4
    assert ds.intrinsics == Intrinsics(W, H, 30, 30, 16, 12)
    f = ds[2]
    assert f.depth[0, 0] == 0.0 and f.depth[0, 1] == 0.0  # 65535 and 0 are "no measurement"
    np.testing.assert_allclose(f.depth[5, 5], 1.5)
    assert f.rgb[5, 5, 0] > 150 and f.rgb[5, 5, 2] < 50  # RGB order
    np.testing.assert_allclose(f.pose, _pose(2), atol=1e-9)


def test_sevenscenes_depth_scale_and_sequences(tmp_path: Path) -> None:
    root = _sevenscenes(tmp_path / "chess" / "seq-01")
    np.testing.assert_allclose(load(root, depth_scale=5000.0)[0].depth[5, 5], 0.3)
    with pytest.raises(DatasetError, match=r"holds sequences \['seq-01'\]: open one sequence folder"):
        load(tmp_path / "chess")


def test_sevenscenes_missing_and_malformed(tmp_path: Path) -> None:
    root = _sevenscenes(tmp_path / "k")
    (root / "frame-000001.depth.png").unlink()
    ds = load(root)
    assert list(ds.indices) == [0, 2, 3]
    assert "frame-000001.pose.txt" in ds.skipped[0].source and "depth.png" in ds.skipped[0].reason
    (root / "frame-000002.pose.txt").write_text("1 0 0 0\n0 1 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(DatasetError, match=r"frame-000002\.pose\.txt:2: expected 4 numbers"):
        load(root)
    (root / "frame-000002.pose.txt").write_text(_pose_text(np.full((4, 4), -np.inf)))
    ds = load(root)
    assert list(ds.indices) == [0, 3] and "non-finite" in ds.report()
    (root / "camera-intrinsics.txt").write_text("30 0 16\n0 30\n0 0 1\n")
    with pytest.raises(DatasetError, match=r"camera-intrinsics\.txt:2"):
        load(root)


def test_sevenscenes_real(shared_data: Path) -> None:
    root = shared_data / "7scenes-kitchen"
    if not root.is_dir():
        pytest.skip(f"{root} not present")
    ds = load(root)
    assert ds.format == "sevenscenes" and len(ds) == 1000
    assert ds.intrinsics == Intrinsics(640, 480, 585, 585, 320, 240)
    f = ds[0]
    assert f.rgb.shape == (480, 640, 3) and f.depth.dtype == np.float32
    zero = float((f.depth == 0).mean())
    assert 0.09 < zero < 0.13  # about 11% holes in frame 0
    valid = f.depth[f.depth > 0]
    assert 0.3 < valid.min() and valid.max() < 8.0
    raw = cv2.imread(str(root / "frame-000000.depth.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(f.depth[raw == 1234], 1.234, rtol=1e-6)
    assert ds[999].index == 999 and ds.poses.shape == (1000, 4, 4)


# ---------------------------------------------------------------- Replica


def _replica(root: Path, poses: int = 6, images: tuple[int, ...] = (0, 1, 2)) -> Path:
    (root / "results").mkdir(parents=True)
    (root / "traj.txt").write_text(
        "".join(" ".join(f"{v:.12g}" for v in _pose(i).ravel()) + "\n" for i in range(poses))
    )
    cam = {"camera": {"w": W, "h": H, "fx": 20.0, "fy": 20.0, "cx": 15.5, "cy": 11.5, "scale": 6553.5}}
    (root / "cam_params.json").write_text(json.dumps(cam))
    for i in images:
        _write_pair(
            root / "results" / f"frame{i:06d}.jpg",
            root / "results" / f"depth{i:06d}.png",
            np.full((H, W), 13107),
        )
    return root


def test_replica_synthetic(tmp_path: Path) -> None:
    ds = load(_replica(tmp_path / "office0", images=(0, 2, 3, 9)))
    assert ds.format == "replica" and list(ds.indices) == [0, 2, 3]
    np.testing.assert_allclose(ds[1].depth, 2.0)
    np.testing.assert_allclose(ds[1].pose, _pose(2), atol=1e-9)
    report = ds.report()
    assert "6 poses in traj.txt; 3 with images (frames 0, 2-3), 3 without images" in report
    assert "frame000009.jpg" in report and "no pose line" in report


def test_replica_bad_line(tmp_path: Path) -> None:
    root = _replica(tmp_path / "r")
    lines = (root / "traj.txt").read_text().splitlines()
    lines[3] = lines[3].rsplit(" ", 1)[0]
    (root / "traj.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"traj\.txt:4: expected 16 numbers"):
        load(root)


def test_replica_real(shared_data: Path) -> None:
    root = shared_data / "replica-office0-mini"
    if not root.is_dir():
        pytest.skip(f"{root} not present")
    ds = load(root)
    assert ds.format == "replica" and len(ds) == 4 and list(ds.indices) == [0, 1, 2, 3]
    assert ds.intrinsics == Intrinsics(1200, 680, 600, 600, 599.5, 339.5)
    assert "2000 poses in traj.txt; 4 with images (frames 0-3), 1996 without images" in ds.report()
    f = ds[3]
    assert f.rgb.shape == (680, 1200, 3) and f.depth.shape == (680, 1200)
    assert 0.1 < float(f.depth[f.depth > 0].min()) and float(f.depth.max()) < 10.0
    traj = np.loadtxt(root / "traj.txt")
    np.testing.assert_array_equal(f.pose, traj[3].reshape(4, 4))


# ---------------------------------------------------------------- TUM


def _tum(root: Path) -> Path:
    root.mkdir()
    rgb_lines, depth_lines = ["# color images"], ["# depth maps"]
    for i in range(5):
        t = 100.0 + i / 30
        _write_pair(root / "rgb" / f"{t:.6f}.png", root / "depth" / f"{t + 0.004:.6f}.png", np.full((H, W), 5000))
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.004:.6f} depth/{t + 0.004:.6f}.png")
    rgb_lines.append("200.000000 rgb/late.png")  # no depth or pose near this time
    gt = ["# timestamp tx ty tz qx qy qz qw"]
    for j in range(30):
        t = 99.99 + j / 100
        gt.append(f"{t:.4f} {0.01 * j} 0 1 0 0 {np.sin(0.01 * j):.9f} {np.cos(0.01 * j):.9f}")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    return root


def test_tum_synthetic(tmp_path: Path) -> None:
    root = _tum(tmp_path / "rgbd_dataset_freiburg1_xyz")
    ds = load(root)
    assert ds.format == "tum" and len(ds) == 5
    assert ds.intrinsics.fx == pytest.approx(517.3 * W / 640)
    assert "late.png" not in str(ds.records) and "rgb.txt:7" in ds.skipped[0].source
    f = ds[3]
    np.testing.assert_allclose(f.depth, 1.0)
    assert f.timestamp == pytest.approx(100.1)
    # nearest ground truth to t = 100.1 is j = 11 (t = 100.10)
    np.testing.assert_allclose(f.pose[:3, 3], [0.11, 0, 1], atol=1e-9)
    qz, qw = np.sin(0.11), np.cos(0.11)
    np.testing.assert_allclose(f.pose[:3, :3], quaternion_pose(np.zeros(3), np.array([0, 0, qz, qw]))[:3, :3])


def test_tum_bad_line(tmp_path: Path) -> None:
    root = _tum(tmp_path / "seq")
    text = (root / "groundtruth.txt").read_text().splitlines()
    text[4] = "100.02 1 2 3"
    (root / "groundtruth.txt").write_text("\n".join(text) + "\n")
    with pytest.raises(DatasetError, match=r"groundtruth\.txt:5: expected a timestamp and 7 fields"):
        load(root)


# ---------------------------------------------------------------- ScanNet


def _scannet(root: Path, n: int = 4, color_size: tuple[int, int] = (W, H)) -> Path:
    for sub in ("color", "depth", "pose", "intrinsic"):
        (root / sub).mkdir(parents=True)
    fc = 20 * color_size[0] / W
    k_color = f"{fc} 0 {color_size[0] / 2} 0\n0 {fc} {color_size[1] / 2} 0\n"
    (root / "intrinsic" / "intrinsic_color.txt").write_text(k_color + "0 0 1 0\n0 0 0 1\n")
    (root / "intrinsic" / "intrinsic_depth.txt").write_text(f"20 0 {W / 2} 0\n0 20 {H / 2} 0\n0 0 1 0\n0 0 0 1\n")
    for i in range(n):
        _write_pair(root / "color" / f"{i}.jpg", root / "depth" / f"{i}.png", np.full((H, W), 2500), color_size)
        if color_size != (W, H):
            cv2.imwrite(str(root / "depth" / f"{i}.png"), np.full((H, W), 2500, np.uint16))
        pose = np.full((4, 4), -np.inf) if i == 1 else _pose(i)
        (root / "pose" / f"{i}.txt").write_text(_pose_text(pose))
    return root


def test_scannet_inf_poses_skipped_and_reported(tmp_path: Path) -> None:
    ds = load(_scannet(tmp_path / "scene0000_00"))
    assert ds.format == "scannet" and list(ds.indices) == [0, 2, 3]
    assert ds.skipped[0].source.endswith("pose/1.txt") and "non-finite" in ds.skipped[0].reason
    np.testing.assert_allclose(ds[0].depth, 2.5)
    assert ds.intrinsics == Intrinsics(W, H, 20, 20, W / 2, H / 2)


def test_scannet_size_mismatch_is_never_silent(tmp_path: Path) -> None:
    root = _scannet(tmp_path / "s", color_size=(2 * W, 2 * H))
    with pytest.raises(DatasetError, match="color is 64x48 but depth is 32x24"):
        load(root)
    small = load(root, size_mismatch="resize_color")
    assert small.intrinsics == Intrinsics(W, H, 20, 20, W / 2, H / 2)
    assert small[0].rgb.shape == (H, W, 3)
    big = load(root, size_mismatch="resize_depth")
    assert big.intrinsics == Intrinsics(2 * W, 2 * H, 40, 40, W, H)
    f = big[0]
    assert f.depth.shape == (2 * H, 2 * W)
    np.testing.assert_allclose(f.depth, 2.5)


def test_detect_each_format(tmp_path: Path) -> None:
    assert detect_format(_sevenscenes(tmp_path / "a")) == "sevenscenes"
    assert detect_format(_replica(tmp_path / "b")) == "replica"
    assert detect_format(_tum(tmp_path / "c")) == "tum"
    assert detect_format(_scannet(tmp_path / "d")) == "scannet"
