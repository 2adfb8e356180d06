"""Online memory refinement on a tiny sim run: the view sent to a scripted vision endpoint, the annotation kept in the
run folder (reloaded, seen by queries, kept on ``map --resume``), bad input, the ``refine`` and ``query`` commands.

Features are SIMULATED (oracle embedder: MiniLM sentence space, so the annotation's text embedding and the
instance features share one space as CLIP's text and image features do).
"""

from __future__ import annotations

import datetime
import json
import shutil
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("pybullet", reason="the simulator needs pybullet (pip install 'o2vmap[sim]')")

from agent_run import build_run, known_object  # noqa: E402
from o2vmap import cli  # noqa: E402
from o2vmap.agent.arguments import ToolArgumentError  # noqa: E402
from o2vmap.agent.planner import PlannerConfig, PlannerNotConfiguredError  # noqa: E402
from o2vmap.agent.refine import DEFAULT_QUESTION, Refiner, RefineReplyError  # noqa: E402
from o2vmap.agent.tools import MapTools  # noqa: E402
from o2vmap.io.annotations import ANNOTATIONS_VERSION, AnnotationsError, read_annotations  # noqa: E402
from scripted_endpoint import FakeEndpoint, image_of, user_text  # noqa: E402

CAPTION = "The screen shows a world map of Europe."
QUERY = "world map"


class _Server:
    def __init__(self, content: str) -> None:
        self.server = FakeEndpoint(lambda body: content)

    def __enter__(self) -> FakeEndpoint:
        return self.server

    def __exit__(self, *args: object) -> None:
        self.server.close()


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return build_run(tmp_path_factory)


@pytest.fixture
def fresh_run(run: tuple[Path, Path], tmp_path: Path) -> Path:
    return Path(shutil.copytree(run[1], tmp_path / "run"))


@pytest.fixture
def vision() -> Iterator[FakeEndpoint]:
    server = FakeEndpoint(lambda body: CAPTION)
    yield server
    server.close()


def _config(endpoint: FakeEndpoint) -> PlannerConfig:
    return PlannerConfig(base_url=endpoint.url, model="vision-model")


def _target(tools: MapTools, run: tuple[Path, Path]) -> int:
    """The known object's instance: not the map's answer to QUERY before any refinement."""
    ident = tools.locate(known_object(run[0])[0])["object_id"]
    before = tools.query_objects(QUERY, top_k=1)["results"][0]
    assert before["id"] != ident and not before["found"] and before["matched"] == "instance"
    return int(ident)


def test_refine_sends_the_rendered_view_and_keeps_the_answer(
    fresh_run: Path, run: tuple[Path, Path], vision: FakeEndpoint
) -> None:
    tools = MapTools.from_run(fresh_run)
    ident = _target(tools, run)
    start = datetime.datetime.now(datetime.timezone.utc)
    result = Refiner(_config(vision), tools).refine(object_id=ident, width=48, height=36)
    # one request, whose image is the view render_view gives for that instance (pixel for pixel)
    (request,) = vision.requests
    body = request["body"]
    assert request["path"] == "/v1/chat/completions" and body["model"] == "vision-model"
    sent = image_of(body)
    view = tools.render_view(object_id=ident, width=48, height=36)
    expected = cv2.imdecode(np.frombuffer(view.png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert sent.shape == (36, 48, 3) and np.array_equal(sent, expected) and sent.std() > 0
    assert f"instance {ident}" in user_text(body) and DEFAULT_QUESTION in user_text(body)
    # the answer, stored as an annotation of the instance: text, text-encoder embedding, the view's pose, the time
    assert result["object_id"] == ident and result["text"] == CAPTION and result["persisted"]
    saved = read_annotations(fresh_run)
    assert (saved.embedder, saved.feature_dim) == ("oracle", tools.mapper.embedder.dim) and len(saved) == 1
    (annotation,) = saved.annotations
    assert annotation.object_id == ident and annotation.text == CAPTION
    encoded = tools.mapper.text.encode(CAPTION)
    assert np.allclose(annotation.embedding, encoded / np.linalg.norm(encoded), atol=1e-6)
    assert np.allclose(annotation.pose, np.array(result["view"]["pose"]), atol=1e-6)
    assert np.allclose(annotation.pose, np.array(view.info["pose"]), atol=1e-6)
    made = datetime.datetime.strptime(annotation.time, "%Y-%m-%dT%H:%M:%S.%fZ").replace(tzinfo=datetime.timezone.utc)
    assert start - datetime.timedelta(seconds=1) <= made <= datetime.datetime.now(datetime.timezone.utc)
    assert annotation.source["model"] == "vision-model" and annotation.source["view"]["width"] == 48
    raw = json.loads((fresh_run / "annotations.json").read_text())
    assert raw["format"] == "o2vmap-annotations" and raw["version"] == ANNOTATIONS_VERSION
    # it survives reloading the run folder, and a query with its words returns that instance first
    reloaded = MapTools.from_run(fresh_run)
    assert [a["text"] for a in reloaded.annotations(ident)["annotations"]] == [CAPTION]
    best = reloaded.query_objects(QUERY, top_k=3)["results"][0]
    assert best["id"] == ident and best["found"] and best["matched"] == "annotation"
    assert best["annotation"] == CAPTION and best["relevancy"] > best["instance_relevancy"]
    where = reloaded.locate(QUERY)
    assert where["found"] and where["object_id"] == ident and "by its annotation" in where["message"]
    # and the instance's own queries are unchanged
    name = known_object(run[0])[0]
    assert reloaded.query_objects(name, top_k=3) == MapTools.from_run(run[1]).query_objects(name, top_k=3)


def test_refine_by_text_locates_the_carrier(fresh_run: Path, run: tuple[Path, Path], vision: FakeEndpoint) -> None:
    tools = MapTools.from_run(fresh_run)
    name, _ = known_object(run[0])
    result = Refiner(_config(vision), tools).refine(text=name, question="What is drawn on it?")
    assert result["object_id"] == tools.mapper.query(name, top_k=1)[0].id and result["located"]["query"] == name
    prompt = user_text(vision.bodies()[0])
    assert "What is drawn on it?" in prompt and repr(name) in prompt
    assert read_annotations(fresh_run).annotations[0].source["located"] == name


def test_refine_refuses_bad_targets_before_sending(fresh_run: Path, vision: FakeEndpoint) -> None:
    tools = MapTools.from_run(fresh_run)
    refiner = Refiner(_config(vision), tools)
    cases = [
        ({}, "object_id, text: give exactly one"),
        ({"object_id": 1, "text": "tray"}, "object_id, text: give exactly one"),
        ({"object_id": 4242}, "object_id: no instance 4242"),
        ({"object_id": -1}, "object_id: expected an integer >= 0"),
        ({"object_id": True}, "object_id: expected an integer"),
        ({"text": "a red fire truck"}, "text: not found"),
        ({"text": "  "}, "text: expected a non-empty text"),
        ({"object_id": 1, "question": ""}, "question: expected a non-empty text"),
        ({"object_id": 1, "width": 4}, "width:"),
    ]
    for kwargs, message in cases:
        with pytest.raises(ToolArgumentError, match="^" + message.split(":")[0]) as error:
            refiner.refine(**kwargs)
        assert message in str(error.value), (kwargs, str(error.value))
    tools.mapper.trainer, trainer = None, tools.mapper.trainer
    try:
        with pytest.raises(ToolArgumentError, match="no neural field"):
            refiner.refine(object_id=1)
    finally:
        tools.mapper.trainer = trainer
    assert vision.requests == [] and not (fresh_run / "annotations.json").exists()


def test_unconfigured_or_empty_replies_store_nothing(fresh_run: Path) -> None:
    tools = MapTools.from_run(fresh_run)
    calls: list[object] = []
    with pytest.raises(PlannerNotConfiguredError):
        Refiner(PlannerConfig(), tools, chat=lambda *a, **k: calls.append(a) or "x").refine(object_id=1)
    assert calls == []
    with _Server("  ```\n```  ") as endpoint:
        with pytest.raises(RefineReplyError, match="vision reply: empty"):
            Refiner(_config(endpoint), tools).refine(object_id=1)
        endpoint.replies.append((503, b"model is loading"))
        with pytest.raises(RuntimeError, match="HTTP 503"):
            Refiner(_config(endpoint), tools).refine(object_id=1)
    assert not (fresh_run / "annotations.json").exists() and len(tools.memory) == 0


def test_a_corrupt_annotations_file_is_left_alone(fresh_run: Path, vision: FakeEndpoint) -> None:
    path = fresh_run / "annotations.json"
    path.write_text('{"format": "o2vmap-annotations", "version": 1, "annotations": [{"object_id": "x"}]}')
    before = path.read_bytes()
    tools = MapTools.from_run(fresh_run)  # still served
    assert tools.memory.error and "annotations[0].object_id" in tools.memory.error
    assert tools.query_objects("tray", top_k=1)["results"][0]["matched"] == "instance"
    assert "error" in tools.annotations()
    with pytest.raises(AnnotationsError, match="cannot add annotations"):
        Refiner(_config(vision), tools).refine(object_id=1)
    assert path.read_bytes() == before


def test_refine_and_query_commands(
    fresh_run: Path, run: tuple[Path, Path], vision: FakeEndpoint, capsys: pytest.CaptureFixture[str]
) -> None:
    ident = _target(MapTools.from_run(fresh_run), run)
    args = ["refine", str(fresh_run), "--object-id", str(ident), "--base-url", vision.url, "--model", "vm"]
    assert cli.main(args + ["--width", "40"]) == 0
    assert CAPTION in capsys.readouterr().out
    assert image_of(vision.bodies()[0]).shape == (30, 40, 3)
    assert cli.main(["query", str(fresh_run), QUERY, "--json"]) == 0
    hits = json.loads(capsys.readouterr().out)
    assert hits[0]["id"] == ident and hits[0]["matched"] == "annotation" and hits[0]["annotation"] == CAPTION
    assert all(h["matched"] == "instance" for h in hits[1:])
    assert cli.main(["query", str(fresh_run), QUERY]) == 0
    assert f"annotation: {CAPTION!r}" in capsys.readouterr().out
    assert cli.main(["refine", str(fresh_run), "--list"]) == 0
    listed = capsys.readouterr().out
    assert CAPTION in listed and "1 annotations" in listed
    assert cli.main(["refine", str(fresh_run), "--object-id", "1"]) == 1  # no endpoint
    assert "--base-url, --model" in capsys.readouterr().err
    assert (
        cli.main(["refine", str(fresh_run), "--text", "a red fire truck", "--base-url", vision.url, "--model", "m"])
        == 1
    )
    assert "text: not found" in capsys.readouterr().err


def test_map_resume_keeps_the_annotations(
    run: tuple[Path, Path], tmp_path: Path, vision: FakeEndpoint, monkeypatch: pytest.MonkeyPatch
) -> None:
    from o2vmap.io.run_folder import read_run_info
    from o2vmap.mapper import Mapper
    from test_cli_run import SETTINGS

    scene, out = run[0], tmp_path / "resumed"
    original = Mapper.add_frame

    def interrupted(self: Mapper, frame: object) -> dict:
        if self.frames_added == 5:
            raise KeyboardInterrupt
        return original(self, frame)

    args = ["map", str(scene), "--out", str(out), "--quiet", "--save-every", "2"]
    for item in SETTINGS:
        args += ["--set", item]
    monkeypatch.setattr(Mapper, "add_frame", interrupted)
    assert cli.main(args) == 130
    monkeypatch.setattr(Mapper, "add_frame", original)
    tools = MapTools.from_run(out)
    ident = int(tools.list_objects()["objects"][0]["id"])
    Refiner(_config(vision), tools).refine(object_id=ident)
    saved = (out / "annotations.json").read_bytes()
    generation = read_run_info(out).generation
    assert cli.main(["map", str(scene), "--out", str(out), "--resume", "--quiet"]) == 0
    assert read_run_info(out).generation > generation  # the resumed run saved again
    assert (out / "annotations.json").read_bytes() == saved  # and left the annotations as they were
    best = MapTools.from_run(out).query_objects(QUERY, top_k=1)["results"][0]
    assert best["id"] == ident and best["matched"] == "annotation"
