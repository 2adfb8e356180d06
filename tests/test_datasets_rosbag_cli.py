"""``o2vmap map BAG --out RUN`` end to end on a ROS 1 bag and a ROS 2 mcap bag of a simulated scene.

The bags use a RealSense driver's topic names and TF (a moving ``map -> base_link`` on /tf, a static camera-to-body
chain on /tf_static); the run must map every frame with the source poses (to 1 mm) and answer a query. Perception is
Felzenszwalb segments + ConSE features (no ground truth in a bag); the field runs a handful of iterations.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="reading bags needs rosbags (pip install 'o2vmap[ros]')")
pytest.importorskip("pybullet", reason="the simulated scene needs pybullet (pip install 'o2vmap[sim]')")

from o2vmap import cli  # noqa: E402
from o2vmap.io.run_folder import read_run_info, read_stats  # noqa: E402
from rosbag_fixtures import BagSpec, write_bag  # noqa: E402
from tiny_run import FRAMES, HEIGHT, TINY_FIELD, WIDTH  # noqa: E402

SETTINGS = ["perception.segmenter=felzenszwalb", "perception.embedder=conse", *TINY_FIELD]


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> tuple[list, Path]:
    from o2vmap.datasets.sim import Simulator

    with Simulator("tabletop", 1, WIDTH, HEIGHT) as sim:
        frames = list(sim.frames(FRAMES))
    return frames, tmp_path_factory.mktemp("bags")


def _map(bag: Path, out: Path, *extra: str) -> int:
    args = ["map", str(bag), "--out", str(out), "--quiet", "--save-every", "0", "--preset", "default"]
    for item in SETTINGS:
        args += ["--set", item]
    return cli.main(args + list(extra))


@pytest.mark.parametrize(
    ("storage", "color", "depth"),
    [("ros1", "rgb8", "16UC1"), ("mcap", "jpeg", "cd16")],
)
def test_map_a_bag_then_query_it(
    source: tuple[list, Path],
    tmp_path: Path,
    storage: str,
    color: str,
    depth: str,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from o2vmap.io.run_access import load_run_for_queries, run_poses

    frames, folder = source
    bag = write_bag(
        folder / (f"{storage}.bag" if storage == "ros1" else storage),
        frames,
        BagSpec(storage=storage, color=color, depth=depth, distractors=True),
    )
    run = tmp_path / "run"
    assert _map(bag, run) == 0
    info = read_run_info(run)
    assert info.frames_added == FRAMES and info.run["dataset"]["format"] == "rosbag"
    assert [s["frame"] for s in read_stats(run)] == list(range(FRAMES))  # every frame mapped
    source_poses = np.stack([f.pose for f in frames])
    poses, indices = run_poses(info)  # read back from the bag the run records
    assert indices.tolist() == list(range(FRAMES))
    assert np.abs(poses[:, :3, 3] - source_poses[:, :3, 3]).max() < 1e-3
    assert np.abs(poses[:, :3, :3] - source_poses[:, :3, :3]).max() < 1e-6
    mapper, _ = load_run_for_queries(run)
    keyframe_poses = [kf.pose for kf in mapper.trainer.keyframes]  # the poses the field was trained with
    assert keyframe_poses
    for pose in keyframe_poses:
        assert np.min(np.abs(source_poses - pose).reshape(FRAMES, -1).max(axis=1)) < 1e-3
    capsys.readouterr()
    assert cli.main(["query", str(run), "table", "--json"]) == 0
    hits = json.loads(capsys.readouterr().out)
    assert isinstance(hits, list) and hits and hits[0]["rank"] == 1 and len(hits[0]["centroid"]) == 3
    log = (run / "log.txt").read_text()
    assert "8 frames from /camera/color/image_raw" in log and "skipped 0 of 8" in log
    assert cli.main(["render", str(run), "--frame", "3", "--out", str(tmp_path / "c.png")]) == 0


def test_map_cli_errors_name_the_topics(source: tuple[list, Path], tmp_path: Path, capsys) -> None:
    frames, folder = source
    bag = write_bag(folder / "two.bag", frames, BagSpec(storage="ros1", extra_color="/camera2/color/image_raw"))
    capsys.readouterr()
    assert _map(bag, tmp_path / "run") == 1
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("o2vmap: error:")]
    assert len(err) == 1 and "/camera/color/image_raw" in err[0] and "/camera2/color/image_raw" in err[0]
    # chosen topics are kept in the run: the poses (render, viewer, agent) and --resume reopen the bag the same way
    from o2vmap.io.run_access import run_poses

    run = tmp_path / "chosen"
    choice = ["--color-topic", "/camera2/color/image_raw", "--camera-info-topic", "/camera/color/camera_info"]
    assert _map(bag, run, "--frames", "0:2", *choice) == 0
    info = read_run_info(run)
    assert info.run["dataset"]["options"] == {
        "color_topic": "/camera2/color/image_raw",
        "camera_info_topic": "/camera/color/camera_info",
    }
    poses, _ = run_poses(info)
    assert np.abs(poses - np.stack([f.pose for f in frames[:2]])).max() < 1e-6
    capsys.readouterr()
    assert cli.main(["map", str(bag), "--out", str(run), "--resume", "--color-topic", "/camera/color/image_raw"]) == 1
    assert "--resume: the run read its dataset with" in capsys.readouterr().err
    assert _map(bag, tmp_path / "run2", "--color-topic", "/nope") == 1
    assert "--color-topic '/nope' is not a topic of this bag" in capsys.readouterr().err
    assert _map(bag, tmp_path / "run3", "--sync-tolerance", "-1") == 1
    assert "sync_tolerance" in capsys.readouterr().err
    scene = tmp_path / "scene"
    from o2vmap.datasets import write_o2v

    write_o2v(scene, frames[:2])
    assert _map(scene, tmp_path / "run4", "--pose-topic", "/odom") == 1  # bag options on a folder
    assert "the o2v format takes no option pose_topic" in capsys.readouterr().err
