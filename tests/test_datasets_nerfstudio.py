"""nerfstudio folders: one written by an independent little script loads with the right poses (OpenGL -> OpenCV) and
intrinsics (pixel-centre convention); the writer round-trips; ``o2vmap sim make --format nerfstudio`` maps."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("pybullet", reason="the simulated scene needs pybullet (pip install 'o2vmap[sim]')")

from o2vmap import cli  # noqa: E402
from o2vmap.datasets import DatasetError, Frame, detect_format, load, read_nerfstudio, write_nerfstudio  # noqa: E402

FRAMES, WIDTH, HEIGHT = 6, 64, 48


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    from o2vmap.datasets.sim import Simulator

    with Simulator("tabletop", 2, WIDTH, HEIGHT) as sim:
        return list(sim.frames(FRAMES))


def _script_folder(root: Path, frames: list[Frame], per_frame: bool = False, depth_unit: float = 0.001) -> Path:
    """What a user's converter writes: nerfstudio's own conventions, written without o2vmap's code."""
    (root / "images").mkdir(parents=True)
    (root / "depths").mkdir()
    k = frames[0].intrinsics
    camera = {"fl_x": k.fx, "fl_y": k.fy, "cx": k.cx + 0.5, "cy": k.cy + 0.5, "w": k.width, "h": k.height}
    entries = []
    for i, f in enumerate(frames):
        cv2.imwrite(str(root / "images" / f"{i:04d}.png"), f.rgb[:, :, ::-1])
        cv2.imwrite(str(root / "depths" / f"{i:04d}.png"), np.round(f.depth / depth_unit).astype(np.uint16))
        opengl = f.pose.copy()
        opengl[:3, 1] *= -1  # camera y up
        opengl[:3, 2] *= -1  # camera looks along -z
        entry = {"file_path": f"images/{i:04d}.png", "depth_file_path": f"depths/{i:04d}.png"}
        entry["transform_matrix"] = opengl.tolist()
        if per_frame:
            entry.update(camera)
        entries.append(entry)
    meta: dict = {"camera_model": "OPENCV", "frames": entries}
    if not per_frame:
        meta.update(camera)
    if depth_unit != 0.001:
        meta["depth_unit_scale_factor"] = depth_unit
    (root / "transforms.json").write_text(json.dumps(meta))
    return root


def test_a_folder_written_by_a_script_loads_with_the_right_poses(tmp_path: Path, frames: list[Frame]) -> None:
    root = _script_folder(tmp_path / "ns", frames)
    assert detect_format(root) == "nerfstudio"
    ds = load(root)
    assert ds.format == "nerfstudio" and len(ds) == FRAMES
    assert np.abs(ds.poses - np.stack([f.pose for f in frames])).max() < 1e-12
    k = ds.intrinsics
    assert k == frames[0].intrinsics, (k, frames[0].intrinsics)
    for got, src in zip(ds, frames, strict=True):
        assert np.array_equal(got.rgb, src.rgb)
        expected = np.round(src.depth / 0.001).astype(np.uint16).astype(np.float32) / np.float32(1000.0)
        assert np.abs(got.depth - expected).max() < 1e-6
        # the camera looks where the source camera looks: a pixel's depth back-projects to the same world point
        v, u = np.argwhere(got.depth > 0)[len(np.argwhere(got.depth > 0)) // 2]
        z = got.depth[v, u]
        x = np.array([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z, 1.0])
        np.testing.assert_allclose(got.pose @ x, src.pose @ x, atol=1e-9)


def test_per_frame_intrinsics_and_depth_unit(tmp_path: Path, frames: list[Frame]) -> None:
    root = _script_folder(tmp_path / "ns", frames, per_frame=True, depth_unit=0.0002)
    meta = json.loads((root / "transforms.json").read_text())
    meta["frames"][2]["fl_x"] = 40.0  # one frame of another camera overrides the focal length
    (root / "transforms.json").write_text(json.dumps(meta))
    ds = read_nerfstudio(root)
    assert ds[0].intrinsics == frames[0].intrinsics and ds[2].intrinsics.fx == 40.0
    assert any("different cameras" in n for n in ds.notes)
    assert np.abs(ds[1].depth - frames[1].depth).max() <= 0.0001 + 1e-6  # 0.2 mm steps
    # a float .npy depth map (nerfstudio reads these too), scaled by the factor
    np.save(root / "depths" / "0000.npy", frames[0].depth / 0.0002)
    meta["frames"][0]["depth_file_path"] = "depths/0000.npy"
    (root / "transforms.json").write_text(json.dumps(meta))
    assert np.abs(read_nerfstudio(root)[0].depth - frames[0].depth).max() < 1e-5


def test_distortion_and_bad_folders(tmp_path: Path, frames: list[Frame]) -> None:
    root = _script_folder(tmp_path / "ns", frames)
    meta = json.loads((root / "transforms.json").read_text())
    meta.update({"k1": -0.2, "k2": 0.03})
    (root / "transforms.json").write_text(json.dumps(meta))
    ds = read_nerfstudio(root)
    assert not np.array_equal(ds[0].rgb, frames[0].rgb) and any("undistorted" in n for n in ds.notes)
    meta["camera_model"] = "OPENCV_FISHEYE"
    (root / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="OPENCV_FISHEYE.*not supported"):
        read_nerfstudio(root)
    for key in ("k1", "k2"):
        del meta[key]
    meta["camera_model"] = "OPENCV"
    meta["frames"][1]["transform_matrix"] = [[1, 0, 0], [0, 1, 0]]
    (root / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=r"frames\[1\]: transform_matrix must be 4x4"):
        read_nerfstudio(root)
    for frame in meta["frames"]:
        del frame["depth_file_path"]
    (root / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="no frame has a depth_file_path"):
        read_nerfstudio(root)
    (root / "transforms.json").write_text("{not json")
    with pytest.raises(DatasetError, match="invalid JSON"):
        read_nerfstudio(root)


def test_writer_round_trip_in_nerfstudio_conventions(tmp_path: Path, frames: list[Frame]) -> None:
    root = write_nerfstudio(tmp_path / "out", frames, objects={1: {"class": "mug"}})
    meta = json.loads((root / "transforms.json").read_text())
    k = frames[0].intrinsics
    assert meta["cx"] == k.cx + 0.5 and meta["fl_x"] == k.fx and meta["depth_unit_scale_factor"] == 0.001
    gl = np.array(meta["frames"][0]["transform_matrix"])
    np.testing.assert_allclose(gl[:3, 2], -frames[0].pose[:3, 2])  # OpenGL cameras look along -z
    np.testing.assert_allclose(gl[:3, 1], -frames[0].pose[:3, 1])
    ds = load(root)
    assert np.abs(ds.poses - np.stack([f.pose for f in frames])).max() < 1e-12
    assert ds.intrinsics == k and ds.ground_truth is not None and ds.ground_truth.class_of(1) == "mug"
    for got, src in zip(ds, frames, strict=True):
        assert np.array_equal(got.rgb, src.rgb) and np.abs(got.depth - src.depth).max() <= 0.0005 + 1e-6
        assert np.array_equal(got.instances, src.instances)
    with pytest.raises(FileExistsError):
        write_nerfstudio(root, frames)


def test_sim_make_nerfstudio_then_map(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "scene"
    assert cli.main(["sim", "make", str(out), "--frames", "6", "--size", "64x48", "--format", "nerfstudio"]) == 0
    ds = load(out)
    assert ds.format == "nerfstudio" and len(ds) == 6 and ds.ground_truth is not None
    assert ds[0].instances is not None and ds[0].instances.max() > 0
    run = tmp_path / "run"
    settings = [
        "perception.segmenter=gt",
        "perception.embedder=oracle",
        "perception.min_mask_area=0",
        "core.instance_min_points=5",
        "field.sampling.num_rays=256",
        "field.color_grid.levels=0",
        "field.optim.first_frame_iters=20",
        "field.optim.iters_per_frame=2",
    ]
    args = ["map", str(out), "--out", str(run), "--quiet", "--preset", "default"]
    args += [a for s in settings for a in ("--set", s)]
    assert cli.main(args) == 0
    capsys.readouterr()
    assert cli.main(["query", str(run), "table", "--json"]) == 0
    hits = json.loads(capsys.readouterr().out)
    assert hits and hits[0]["rank"] == 1
