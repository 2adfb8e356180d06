"""``o2vmap map --rerun-save FILE.rrd``: frames, the growing map and instance boxes logged to rerun, read back.

No rerun viewer is spawned. The recording is read back with ``rerun.chunk.RrdReader`` (rerun-sdk 0.41, the
``rerun`` extra); the test is skipped when rerun-sdk is not installed. Without it, ``--rerun`` fails with an error
naming the extra (tested always).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from o2vmap import cli


def test_rerun_missing_names_the_extra(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun -> ImportError
    out = tmp_path / "run"
    assert cli.main(["map", str(tmp_path), "--out", str(out), "--rerun-save", str(tmp_path / "x.rrd")]) == 1
    err = capsys.readouterr().err
    assert "--rerun-save: rerun-sdk is not installed" in err and "pip install 'o2vmap[rerun]'" in err
    assert cli.main(["map", str(tmp_path), "--out", str(out), "--rerun"]) == 1
    assert "--rerun: rerun-sdk is not installed" in capsys.readouterr().err
    assert not out.exists()  # refused before anything was written


def test_rerun_argument_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("rerun", reason="rerun-sdk is not installed (pip install 'o2vmap[rerun]')")
    out = tmp_path / "run"
    assert cli.main(["map", str(tmp_path), "--out", str(out), "--rerun-save", str(tmp_path / "x.txt")]) == 1
    assert "--rerun-save: expected a .rrd file" in capsys.readouterr().err
    args = ["map", str(tmp_path), "--out", str(out), "--rerun-save", str(tmp_path / "x.rrd"), "--rerun-every", "0"]
    assert cli.main(args) == 1
    assert "--rerun-every" in capsys.readouterr().err


def _camera_with_down(y_axis: list[float]) -> np.ndarray:
    """A camera-to-world pose whose image-down (camera y) axis is ``y_axis``."""
    y = np.asarray(y_axis, np.float64) / np.linalg.norm(y_axis)
    z = np.array([1.0, 0.0, 0.0]) if abs(y[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    z = z - y * (z @ y)
    z /= np.linalg.norm(z)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([np.cross(y, z), y, z], axis=1)
    return pose


def test_world_up_comes_from_the_run_poses_not_the_first_camera() -> None:
    from o2vmap.viz.rerun_log import up_coordinates

    tilted = _camera_with_down([0.0, -1.0, -0.3])  # looks down at the table: its image-up is mostly +y
    level = [_camera_with_down([0.05 * i, 0.1, -1.0]) for i in range(5)]
    poses = np.stack([tilted, *level])
    assert up_coordinates(poses[:1])[1] == "RIGHT_HAND_Y_UP"  # the first camera alone would say y-up
    up, name = up_coordinates(poses)
    assert name == "RIGHT_HAND_Z_UP" and up.tolist() == [0.0, 0.0, 1.0]
    assert up_coordinates(poses, max_frames=1)[1] == "RIGHT_HAND_Y_UP"  # only the first max_frames count
    assert up_coordinates(np.zeros((0, 4, 4)))[1] == "RIGHT_HAND_Z_UP"


def _columns(chunks: list, entity: str, column: str) -> list:
    """All values of one column of one entity over the recording's chunks, in frame order."""
    rows: list[tuple[int, object]] = []
    for chunk in chunks:
        if chunk.entity_path == entity:
            batch = chunk.to_record_batch()
            rows += zip(batch.column("frame").to_pylist(), batch.column(column).to_pylist(), strict=True)
    return [value for _, value in sorted(rows, key=lambda r: r[0])]


def test_rerun_save_records_frames_map_and_boxes(tmp_path: Path) -> None:
    pytest.importorskip("pybullet", reason="the simulator needs pybullet (pip install 'o2vmap[sim]')")
    pytest.importorskip("rerun", reason="rerun-sdk is not installed (pip install 'o2vmap[rerun]')")
    from o2vmap.datasets.sim import make_scene
    from o2vmap.io.run_folder import read_run_info
    from test_cli_run import FRAMES, HEIGHT, WIDTH, _map_args

    scene = make_scene(tmp_path / "tabletop", "tabletop", FRAMES, 0, WIDTH, HEIGHT)
    out, rrd = tmp_path / "run", tmp_path / "rec" / "map.rrd"
    assert cli.main(_map_args(scene, out, "--rerun-save", str(rrd), "--rerun-every", "3")) == 0
    assert rrd.is_file() and rrd.stat().st_size > 50_000  # 8 RGB-D frames and 4 map snapshots
    from rerun.chunk import RrdReader

    reader = RrdReader(rrd)
    assert [r.application_id for r in reader.recordings()] == ["o2vmap"]
    chunks = list(reader.stream().collect().stream())
    entities = {c.entity_path for c in chunks}
    expected = {
        "/world",
        "/world/camera",
        "/world/camera/image",
        "/world/camera/image/rgb",
        "/world/camera/image/depth",
        "/world/map/points",
        "/world/instances",
        "/stats/seconds/total",
        "/stats/leaves",
    }
    assert expected <= entities, expected - entities
    frames = sorted(
        f
        for c in chunks
        if c.entity_path == "/world/camera/image/rgb"
        for f in c.to_record_batch()["frame"].to_pylist()
    )
    assert frames == list(range(FRAMES))
    translations = np.array(_columns(chunks, "/world/camera", "Transform3D:translation")).reshape(FRAMES, 3)
    poses = np.loadtxt(scene / "poses.txt").reshape(-1, 4, 4)
    assert np.allclose(translations, poses[:, :3, 3], atol=1e-5)
    points = _columns(chunks, "/world/map/points", "Points3D:positions")
    summary = read_run_info(out).manifest["summary"]
    assert len(points) == 4  # frames 0, 3, 6 and the last (7)
    assert [len(p) for p in points] == sorted(len(p) for p in points) and len(points[-1]) == summary["leaves"]
    labels = _columns(chunks, "/world/instances", "Boxes3D:labels")[-1]
    assert labels == [f"#{i}" for i in range(summary["instances"])]
