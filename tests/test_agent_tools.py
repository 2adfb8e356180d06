"""The agent tools (``o2vmap.agent.tools.MapTools``) on a tiny mapped sim run: answers, errors, rendered PNGs.

Features are SIMULATED from ground truth (oracle embedder); the known object is the scene's most visible one.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import cv2
import numpy as np
import pytest

pytest.importorskip("pybullet", reason="the simulator needs pybullet (pip install 'o2vmap[sim]')")

from agent_run import FRAMES, HEIGHT, WIDTH, build_run, known_object  # noqa: E402
from o2vmap.agent.arguments import MAX_PIXELS, ToolArgumentError  # noqa: E402
from o2vmap.agent.tools import (  # noqa: E402
    DEFAULT_CAMERA,
    FOUND_RELEVANCY,
    MapTools,
    _recorded_poses,
    relevancy_confidence,
)
from o2vmap.agent.viewpoint import look_at  # noqa: E402
from o2vmap.io.run_access import run_poses  # noqa: E402
from o2vmap.io.run_folder import read_run_info  # noqa: E402


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return build_run(tmp_path_factory)


@pytest.fixture(scope="module")
def tools(run: tuple[Path, Path]) -> MapTools:
    return MapTools.from_run(run[1])


def _json_roundtrip(value: dict) -> dict:
    """The value survives strict JSON (no NaN, only plain types)."""
    return json.loads(json.dumps(value, allow_nan=False))


def _png(data: bytes) -> np.ndarray:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert image is not None
    return image


def test_list_objects_matches_the_saved_instances(tools: MapTools, run: tuple[Path, Path]) -> None:
    listed = _json_roundtrip(tools.list_objects())
    saved = json.loads((run[1] / "instances.json").read_text())
    assert listed["count"] == len(saved) == len(listed["objects"]) > 0
    assert [o["id"] for o in listed["objects"]] == [s["id"] for s in saved]
    for obj, ref in zip(listed["objects"], saved, strict=True):
        assert np.allclose(obj["centroid"], ref["centroid"], atol=1e-5)
        assert np.allclose(obj["size"], np.subtract(ref["extent_max"], ref["extent_min"]), atol=1e-5)
        assert obj["point_count"] == ref["point_count"] > 0
        assert 0 <= obj["first_frame"] <= obj["last_frame"] < FRAMES and obj["observations"] >= 1


def test_query_objects_finds_the_known_object(tools: MapTools, run: tuple[Path, Path]) -> None:
    name, truth = known_object(run[0])
    answer = _json_roundtrip(tools.query_objects(name, top_k=3))
    assert answer["query"] == name and 1 <= answer["count"] == len(answer["results"]) <= 3
    best = answer["results"][0]
    assert np.linalg.norm(np.array(best["centroid"]) - truth) < 0.10, (best["centroid"], truth)
    assert [r["rank"] for r in answer["results"]] == list(range(1, answer["count"] + 1))
    scores = [r["score"] for r in answer["results"]]
    assert scores == sorted(scores, reverse=True)
    assert best["found"] and best["relevancy"] > FOUND_RELEVANCY
    assert best["confidence"] == relevancy_confidence(best["relevancy"])
    assert all(lo <= hi for lo, hi in zip(best["extent_min"], best["extent_max"], strict=True))


def test_locate_gives_position_and_confidence(tools: MapTools, run: tuple[Path, Path]) -> None:
    name, truth = known_object(run[0])
    where = _json_roundtrip(tools.locate(f"  {name} "))
    top = tools.query_objects(name, top_k=1)["results"][0]
    assert where["found"] and where["query"] == name and where["object_id"] == top["id"]
    assert where["position"] == top["centroid"]
    assert np.linalg.norm(np.array(where["position"]) - truth) < 0.10
    assert 0.0 < where["confidence"] <= 1.0 and where["confidence"] == relevancy_confidence(where["relevancy"])


def test_locate_says_not_found(tools: MapTools) -> None:
    absent = _json_roundtrip(tools.locate("a red fire truck"))
    assert absent["relevancy"] <= FOUND_RELEVANCY  # the sim has no vehicle
    assert not absent["found"] and absent["confidence"] == 0.0 and absent["message"].startswith("not found")
    empty_mapper = SimpleNamespace(query=lambda text, top_k: [], instances=list, trainer=None)
    empty = MapTools(empty_mapper).locate("mug")
    assert empty["found"] is False and empty["position"] is None and "no instance" in empty["message"]
    assert MapTools(empty_mapper).query_objects("mug")["results"] == []


def test_relevancy_confidence_mapping() -> None:
    assert relevancy_confidence(0.5) == 0.0 and relevancy_confidence(0.2) == 0.0
    assert relevancy_confidence(0.75) == 0.5 and relevancy_confidence(1.0) == 1.0
    assert relevancy_confidence(float("nan")) == 0.0


def test_render_view_of_an_object(tools: MapTools, run: tuple[Path, Path]) -> None:
    name, _ = known_object(run[0])
    ident = tools.locate(name)["object_id"]
    view = tools.render_view(object_id=ident, width=40, height=30)
    image = _png(view.png)
    assert image.shape == (30, 40, 3) and image.std() > 0
    info = _json_roundtrip(view.info)
    assert info["mode"] == "color" and info["object_id"] == ident and (info["width"], info["height"]) == (40, 30)
    assert 0 <= info["reference_frame"] < FRAMES
    seen = next(o for o in tools.list_objects()["objects"] if o["id"] == ident)
    assert seen["first_frame"] <= tools.camera_frames[info["reference_frame"]] <= seen["last_frame"]
    pose = np.array(info["pose"])
    centroid = np.array(tools.locate(name)["position"])
    to_object = centroid - pose[:3, 3]
    assert np.dot(pose[:3, 2], to_object / np.linalg.norm(to_object)) > 0.999  # the optical axis hits the centroid
    # the relevance view of the same object: the object (image centre) is more relevant than the image on average
    relevance = _png(tools.render_view(object_id=ident, query=name, width=40, height=30).png).astype(float)
    red_minus_blue = relevance[..., 2] - relevance[..., 0]  # JET colormap, BGR: red = high
    assert red_minus_blue[12:18, 17:23].mean() > red_minus_blue.mean()


def test_render_view_at_a_pose_defaults_to_the_run_camera(tools: MapTools, run: tuple[Path, Path]) -> None:
    pose = np.array([float(x) for x in (run[0] / "poses.txt").read_text().splitlines()[3].split()]).reshape(4, 4)
    view = tools.render_view(pose=pose.tolist())
    assert _png(view.png).shape == (HEIGHT, WIDTH, 3)
    flat = tools.render_view(pose=pose.reshape(-1).tolist(), query="table", height=24)
    assert _png(flat.png).shape == (24, 32, 3) and flat.info["mode"] == "relevance"


def _pose(scale: float = 1.0) -> list[list[float]]:
    matrix = np.eye(4)
    matrix[:3, :3] *= scale
    matrix[:3, 3] = (0.0, -1.5, 1.2)
    return matrix.tolist()


@pytest.mark.parametrize(
    ("call", "name"),
    [
        (lambda t: t.query_objects(""), "text:"),
        (lambda t: t.query_objects(None), "text:"),
        (lambda t: t.query_objects("mug", top_k=0), "top_k:"),
        (lambda t: t.query_objects("mug", top_k=True), "top_k:"),
        (lambda t: t.query_objects("mug", top_k=2.5), "top_k:"),
        (lambda t: t.locate("   "), "text:"),
        (lambda t: t.render_view(), "pose, object_id:"),
        (lambda t: t.render_view(pose=_pose(), object_id=0), "pose, object_id:"),
        (lambda t: t.render_view(object_id=99999), "object_id: no instance 99999"),
        (lambda t: t.render_view(object_id=-1), "object_id:"),
        (lambda t: t.render_view(object_id="zero"), "object_id:"),
        (lambda t: t.render_view(pose=[[1.0, 0.0, 0.0]]), "pose: expected a 4x4 matrix"),
        (lambda t: t.render_view(pose=[["a"] * 4] * 4), "pose:"),
        (lambda t: t.render_view(pose=_pose(scale=2.0)), "pose: not a rigid transform"),
        (lambda t: t.render_view(object_id=0, width=4), "width:"),
        (lambda t: t.render_view(object_id=0, height=2000), "height:"),
        (lambda t: t.render_view(object_id=0, width=1024, height=1024), "width, height:"),
        (lambda t: t.render_view(object_id=0, query=" "), "query:"),
    ],
)
def test_bad_arguments_name_the_argument(tools: MapTools, call: object, name: str) -> None:
    with pytest.raises(ToolArgumentError) as error:
        call(tools)  # type: ignore[operator]
    assert str(error.value).startswith(name), str(error.value)


def test_size_limit_is_the_documented_one(tools: MapTools) -> None:
    with pytest.raises(ToolArgumentError, match=str(MAX_PIXELS)):
        tools.render_view(object_id=0, width=1000, height=1000)


def test_map_info(tools: MapTools, run: tuple[Path, Path]) -> None:
    info = _json_roundtrip(tools.map_info())
    saved = read_run_info(run[1])
    assert info["frames"] == saved.frames_added == FRAMES
    assert info["instances"] == tools.list_objects()["count"] and info["leaves"] >= info["base_voxels"] > 0
    assert info["embedder"] == "oracle" and info["segmenter"] == "gt" and info["simulated_features"] is True
    assert info["config"]["voxel_size"] == saved.manifest["config"]["core"]["voxel_size"]
    assert (info["camera"]["width"], info["camera"]["height"]) == (WIDTH, HEIGHT)
    assert info["recorded_poses"] == FRAMES and info["run"]["generation"] == saved.generation


class _SphereMapper:
    """A mapper whose "field" is a white sphere on black, ray cast exactly (``trainer.render``'s signature)."""

    def __init__(self, center: tuple[float, float, float] = (0.0, 0.0, 0.0), radius: float = 0.3) -> None:
        self.center, self.radius = np.asarray(center, np.float64), float(radius)
        self.trainer = self

    def render(self, pose: np.ndarray, K: np.ndarray, width: int, height: int) -> SimpleNamespace:
        u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1) @ pose[:3, :3].T
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        offset = pose[:3, 3] - self.center
        b = rays @ offset
        hit = b**2 - (offset @ offset - self.radius**2) >= 0.0
        return SimpleNamespace(color=np.repeat(hit[..., None], 3, axis=-1).astype(np.float32))

    def instances(self) -> list[dict[str, Any]]:
        c, r = self.center, self.radius
        box = {"extent_min": (c - r).tolist(), "extent_max": (c + r).tolist(), "point_count": 1, "observations": 1}
        return [{"id": 0, "centroid": c.tolist(), "first_frame": 0, "last_frame": 0} | box]


def _extent(image: np.ndarray) -> tuple[int, int]:
    """Pixel width and height of the white region of a rendered view."""
    rows, cols = np.nonzero(image[..., 0] > 127)
    assert rows.size, "nothing rendered"
    assert 0 < cols.min() and cols.max() < image.shape[1] - 1 and 0 < rows.min() and rows.max() < image.shape[0] - 1
    return int(cols.max() - cols.min() + 1), int(rows.max() - rows.min() + 1)


@pytest.mark.parametrize("size", [(64, 32), (32, 64), (48, 48), (80, 60)])
def test_a_sphere_renders_round_at_any_requested_size(size: tuple[int, int]) -> None:
    tools = MapTools(_SphereMapper(), intrinsics=DEFAULT_CAMERA)  # a 320x240 camera
    pose = look_at((0.0, -2.5, 0.0), (0.0, 0.0, 0.0))
    for view in (
        tools.render_view(pose=pose.tolist(), width=size[0], height=size[1]),
        tools.render_view(object_id=0, width=size[0], height=size[1]),  # the object view frames it
    ):
        image = _png(view.png)
        assert image.shape[:2] == (size[1], size[0])
        width, height = _extent(image)
        assert abs(width - height) <= 1, (size, width, height)  # round, not stretched


class _OverlapMapper:
    """A mapper that detects calls running at the same time (it has no lock of its own)."""

    def __init__(self) -> None:
        self.trainer = None
        self.active = 0
        self.overlaps = 0
        self.calls = 0
        self._guard = threading.Lock()

    def query(self, text: str, top_k: int) -> list[Any]:
        with self._guard:
            self.active += 1
            self.calls += 1
            overlapping = self.active > 1
        time.sleep(0.01)  # long enough for any unserialised caller to get in
        with self._guard:
            self.overlaps += overlapping or self.active > 1
            self.active -= 1
        return []

    def instances(self) -> list[dict[str, Any]]:
        return []


def _hammer(call: Any, threads: int = 4, calls: int = 5) -> None:
    """``call()`` from ``threads`` threads at once, ``calls`` times each."""
    start = threading.Barrier(threads)

    def worker() -> None:
        start.wait()
        for _ in range(calls):
            call()

    workers = [threading.Thread(target=worker) for _ in range(threads)]
    for worker_thread in workers:
        worker_thread.start()
    for worker_thread in workers:
        worker_thread.join()


def test_tool_calls_never_overlap_on_the_mapper() -> None:
    unguarded = _OverlapMapper()
    _hammer(lambda: unguarded.query("mug", 1))
    assert unguarded.overlaps > 0  # the detector sees overlapping callers
    mapper = _OverlapMapper()
    tools = MapTools(mapper)
    _hammer(lambda: (tools.locate("mug"), tools.query_objects("mug", top_k=2)))
    assert mapper.calls == 40 and mapper.overlaps == 0


def test_recorded_poses_stop_at_the_run_position(run: tuple[Path, Path], caplog: pytest.LogCaptureFixture) -> None:
    info = read_run_info(run[1])
    recorded = np.loadtxt(run[0] / "poses.txt").reshape(-1, 4, 4)
    poses, frames = run_poses(info)
    assert np.allclose(poses, recorded) and frames.tolist() == list(range(FRAMES))
    interrupted = SimpleNamespace(path=info.path, run=info.run | {"position": 3}, frames_added=3)
    poses, frames = run_poses(interrupted)  # an interrupted run: only the frames it mapped
    assert np.allclose(poses, recorded[:3]) and frames.tolist() == [0, 1, 2]
    every_other = info.run | {"position": 2, "dataset": info.run["dataset"] | {"frames": "1::2"}}
    poses, frames = run_poses(SimpleNamespace(path=info.path, run=every_other, frames_added=2))
    assert np.allclose(poses, recorded[[1, 3]]) and frames.tolist() == [1, 3]
    broken = {
        "no dataset": {"dataset": None},
        "not an object": {"dataset": "elsewhere"},
        "gone": {"dataset": {"path": str(run[0] / "nowhere")}},
        "bad selection": {"dataset": info.run["dataset"] | {"frames": "a:b"}},
        "bad position": {"dataset": info.run["dataset"], "position": "x"},
    }
    keyframes = SimpleNamespace(trainer=SimpleNamespace(keyframes=[SimpleNamespace(pose=recorded[5])]))
    for case, run_info in broken.items():
        caplog.clear()
        bad = SimpleNamespace(path=info.path, run=run_info, frames_added=1)
        with caplog.at_level(logging.WARNING):
            poses, frames = run_poses(bad)
        assert poses.shape == (0, 4, 4) and frames.shape == (0,), case
        assert "no recorded camera poses" in caplog.text, case
        fallback, numbers = _recorded_poses(keyframes, bad)  # the tools fall back to the field's keyframes
        assert np.allclose(fallback, recorded[5:6]) and numbers is None, case
        assert _recorded_poses(SimpleNamespace(trainer=None), bad) == (None, None), case


def test_concurrent_calls_give_the_same_answer(tools: MapTools, run: tuple[Path, Path]) -> None:
    name, _ = known_object(run[0])
    expected = tools.query_objects(name, top_k=2)
    answers: list[dict] = []
    threads = [threading.Thread(target=lambda: answers.append(tools.query_objects(name, top_k=2))) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert answers == [expected] * 4
