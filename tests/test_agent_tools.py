"""The agent tools (``o2vmap.agent.tools.MapTools``) on a tiny mapped sim run: answers, errors, rendered PNGs.

Features are SIMULATED from ground truth (oracle embedder); the known object is the scene's most visible one.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

pytest.importorskip("pybullet", reason="the simulator needs pybullet (pip install 'o2vmap[sim]')")

from agent_run import FRAMES, HEIGHT, WIDTH, build_run, known_object  # noqa: E402
from o2vmap.agent.arguments import MAX_PIXELS, ToolArgumentError  # noqa: E402
from o2vmap.agent.tools import FOUND_RELEVANCY, MapTools, relevancy_confidence  # noqa: E402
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
