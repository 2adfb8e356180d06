"""Frame, Intrinsics, pose validation and the o2v reader/writer."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from o2vmap.datasets import DatasetError, Frame, Intrinsics, O2VWriter, load, read_o2v, write_o2v
from o2vmap.datasets.poses import pose_problem, quaternion_pose

K = Intrinsics(32, 24, 30.0, 31.0, 15.5, 11.5)


def random_pose(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return quaternion_pose(rng.normal(size=3), q)


def make_frames(n: int, seed: int = 0, instances: bool = False) -> list[Frame]:
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n):
        depth = rng.uniform(0.3, 5.0, size=(K.height, K.width)).astype(np.float32)
        depth[rng.random(depth.shape) < 0.1] = 0.0
        inst = rng.integers(0, 5, size=depth.shape).astype(np.int32) if instances else None
        frames.append(
            Frame(
                rgb=rng.integers(0, 256, size=(K.height, K.width, 3), dtype=np.uint8),
                depth=depth,
                pose=random_pose(rng),
                intrinsics=K,
                index=i,
                timestamp=i / 30,
                instances=inst,
            )
        )
    return frames


def test_intrinsics_matrix_and_resize() -> None:
    np.testing.assert_allclose(K.matrix(), [[30, 0, 15.5], [0, 31, 11.5], [0, 0, 1]])
    half = K.resized(16, 12)
    assert (half.fx, half.fy, half.cx, half.cy) == (15.0, 15.5, 7.5, 5.5)
    assert Intrinsics.from_matrix(K.matrix(), 32, 24) == K
    with pytest.raises(ValueError, match="fx and fy must be positive"):
        Intrinsics(10, 10, 0.0, 1.0, 5, 5)
    with pytest.raises(ValueError, match="width and height"):
        Intrinsics(0, 10, 1.0, 1.0, 5, 5)


def test_frame_validates_shapes_and_dtypes() -> None:
    f = make_frames(1)[0]
    with pytest.raises(ValueError, match="Frame.depth"):
        Frame(f.rgb, f.depth.astype(np.float64), f.pose, K, 0, 0.0)
    with pytest.raises(ValueError, match="Frame.rgb"):
        Frame(f.rgb[:-1], f.depth, f.pose, K, 0, 0.0)
    with pytest.raises(ValueError, match="Frame.pose"):
        Frame(f.rgb, f.depth, np.eye(3), K, 0, 0.0)


def test_pose_problem() -> None:
    assert pose_problem(np.eye(4)) is None
    assert pose_problem(random_pose(np.random.default_rng(1))) is None
    bad = np.eye(4)
    bad[0, 0] = np.inf
    assert pose_problem(bad) == "non-finite values"
    scaled = np.eye(4)
    scaled[:3, :3] *= 1.1
    assert "orthonormal" in pose_problem(scaled)
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    assert "determinant" in pose_problem(mirror)
    row = np.eye(4)
    row[3, 0] = 1.0
    assert "last row" in pose_problem(row)


def test_o2v_round_trip(tmp_path: Path) -> None:
    frames = make_frames(5, instances=True)
    objects = {1: {"class": "mug"}, 2: {"class": "teddy bear"}, 3: {"class": "mug"}, 4: {"class": "duck"}}
    queries = [{"text": "a mug", "classes": ["mug"]}]
    write_o2v(tmp_path / "s", frames, depth_scale=5000.0, objects=objects, queries=queries)
    ds = load(tmp_path / "s")
    assert ds.format == "o2v" and len(ds) == 5 and ds.intrinsics == K
    for a, b in zip(frames, ds, strict=True):
        np.testing.assert_array_equal(a.rgb, b.rgb)
        np.testing.assert_allclose(a.depth, b.depth, atol=0.5 / 5000 + 1e-6)
        assert np.all((a.depth == 0) == (b.depth == 0))
        np.testing.assert_array_equal(a.pose, b.pose)  # %.17g round-trips float64 exactly
        np.testing.assert_array_equal(a.instances, b.instances)
        assert b.depth.dtype == np.float32 and b.rgb.dtype == np.uint8
    assert ds.ground_truth is not None
    assert ds.ground_truth.class_of(2) == "teddy bear"
    assert ds.ground_truth.queries == queries


def test_o2v_default_queries_and_slicing(tmp_path: Path) -> None:
    write_o2v(tmp_path / "s", make_frames(6), objects={1: {"class": "mug"}, 7: {"class": "duck"}})
    ds = read_o2v(tmp_path / "s")
    assert ds.ground_truth.queries == [
        {"text": "duck", "classes": ["duck"]},
        {"text": "mug", "classes": ["mug"]},
    ]
    view = ds[1:6:2]
    assert len(view) == 3 and list(view.indices) == [1, 3, 5]
    assert view[-1].index == 5 and len(ds) == 6
    assert ds[-1].index == 5
    with pytest.raises(IndexError, match="out of range"):
        ds[6]
    assert ds.poses.shape == (6, 4, 4)


def test_o2v_writer_rejects_bad_input(tmp_path: Path) -> None:
    frames = make_frames(2)
    with O2VWriter(tmp_path / "s", K, depth_scale=1000.0) as w:
        far = Frame(frames[0].rgb, np.full((24, 32), 70.0, np.float32), frames[0].pose, K, 0, 0.0)
        with pytest.raises(ValueError, match="exceeds 65.535 m"):
            w.write(far)
        other = Intrinsics(32, 24, 10, 10, 16, 12)
        with pytest.raises(ValueError, match="intrinsics"):
            w.write(Frame(frames[0].rgb, frames[0].depth, frames[0].pose, other, 0, 0.0))
        w.write(frames[0])
    with pytest.raises(FileExistsError, match="not empty"):
        O2VWriter(tmp_path / "s", K)
    assert len(read_o2v(tmp_path / "s")) == 1


def test_o2v_malformed_folders(tmp_path: Path) -> None:
    root = write_o2v(tmp_path / "s", make_frames(3))
    poses = (root / "poses.txt").read_text().splitlines()
    # a bad pose line: error names the file and the line
    (root / "poses.txt").write_text("\n".join([poses[0], "1 2 3", poses[2]]) + "\n")
    with pytest.raises(DatasetError, match=r"poses\.txt:2: expected 16 numbers"):
        read_o2v(root)
    (root / "poses.txt").write_text("\n".join([poses[0], poses[1].replace(" ", " x ", 1), poses[2]]) + "\n")
    with pytest.raises(DatasetError, match=r"poses\.txt:2: cannot parse"):
        read_o2v(root)
    # a non-rigid pose raises by default, is skipped (and reported) on request; a non-finite one is refused (o2v
    # has no lost-tracking marker: skipping it would shift every later frame of a selection)
    shear = " ".join(["1", "0.5"] + ["0"] * 3 + ["1"] + ["0"] * 4 + ["1", "0", "0", "0", "0", "1"])
    (root / "poses.txt").write_text("\n".join([poses[0], shear, poses[2]]) + "\n")
    with pytest.raises(DatasetError, match=r"poses\.txt:2: invalid camera-to-world pose"):
        read_o2v(root)
    ds = read_o2v(root, invalid_poses="skip")
    assert list(ds.indices) == [0, 2] and "poses.txt:2" in ds.skipped[0].source
    for bad in (" ".join(["inf"] * 16), " ".join(["nan"] + poses[1].split()[1:])):
        (root / "poses.txt").write_text("\n".join([poses[0], bad, poses[2]]) + "\n")
        with pytest.raises(DatasetError, match=r"poses\.txt:2: invalid camera-to-world pose: non-finite"):
            read_o2v(root)
        with pytest.raises(DatasetError, match=r"poses\.txt:2: .*non-finite"):
            read_o2v(root, invalid_poses="skip")
    (root / "poses.txt").write_text("\n".join(poses) + "\n")
    # missing image: skipped and reported, or an error naming the file when strict
    (root / "depth" / "000001.png").unlink()
    ds = read_o2v(root)
    assert list(ds.indices) == [0, 2] and "depth/000001.png" in ds.report()
    with pytest.raises(FileNotFoundError, match=r"depth/000001\.png"):
        read_o2v(root, strict=True)
    # wrong image size: error names the file
    cv2.imwrite(str(root / "depth" / "000001.png"), np.zeros((10, 10), np.uint16))
    with pytest.raises(DatasetError, match=r"000001\.png: color is 32x24 but depth is 10x10"):
        read_o2v(root)[1]
    frame = read_o2v(root, size_mismatch="resize_depth")[1]
    assert frame.depth.shape == (24, 32)
    # intrinsics.json problems name the file and key
    (root / "intrinsics.json").write_text(json.dumps({"width": 32, "height": 24, "fx": 1}))
    with pytest.raises(DatasetError, match=r"intrinsics\.json: missing keys \['fy', 'cx', 'cy', 'depth_scale'\]"):
        read_o2v(root)
    (root / "intrinsics.json").write_text('{"width": 32,\n "height": }')
    with pytest.raises(DatasetError, match=r"intrinsics\.json:2: invalid JSON"):
        read_o2v(root)
    (root / "intrinsics.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"intrinsics\.json"):
        read_o2v(root)


def test_load_detects_and_rejects(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="not found"):
        load(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="cannot tell the dataset format"):
        load(tmp_path / "empty")
    with pytest.raises(ValueError, match="format must be one of"):
        load(tmp_path / "empty", format="kitti")


def test_o2v_accepts_jpg_color(tmp_path: Path) -> None:
    root = write_o2v(tmp_path / "s", make_frames(2))
    for i in range(2):
        png = root / "rgb" / f"{i:06d}.png"
        assert cv2.imwrite(str(png.with_suffix(".jpg")), cv2.imread(str(png)))
        png.unlink()
    ds = read_o2v(root)
    assert len(ds) == 2 and ds.records[0].color.suffix == ".jpg"
    assert ds[1].rgb.shape == (24, 32, 3)
    assert [f.index for f in ds[::-1]] == [1, 0]
    assert "frames=2" in repr(ds) and "o2v" in ds.report()
