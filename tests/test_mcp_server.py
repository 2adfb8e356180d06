"""``o2vmap serve-mcp``: a real MCP client session (official SDK, stdio) against the server on a tiny sim run.

One session (the server process loads the run once) makes all calls in a module fixture; the tests check them.
"""

from __future__ import annotations

import base64
import json
import os
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

pytest.importorskip("pybullet", reason="the simulator needs pybullet (pip install 'o2vmap[sim]')")
pytest.importorskip("mcp", reason="serve-mcp needs the mcp SDK (pip install 'o2vmap[agent]')")

import anyio  # noqa: E402
from mcp import ClientSession, StdioServerParameters, stdio_client  # noqa: E402

import o2vmap  # noqa: E402
from agent_run import FRAMES, build_run, known_object  # noqa: E402
from o2vmap import cli  # noqa: E402

TOOLS = {"list_objects", "query_objects", "locate", "render_view", "map_info"}


def _server_env() -> dict[str, str]:
    """PYTHONPATH with this o2vmap's source folder first, so the child imports the same package (dev tree or install)."""
    package_root = str(Path(o2vmap.__file__).resolve().parents[1])
    paths = [package_root] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    return {"PYTHONPATH": os.pathsep.join(paths), "OMP_NUM_THREADS": "1"}


async def _session(run_dir: Path, pose: list[list[float]], name: str) -> dict[str, Any]:
    params = StdioServerParameters(
        command=sys.executable, args=["-m", "o2vmap.cli", "serve-mcp", str(run_dir)], env=_server_env()
    )
    out: dict[str, Any] = {}
    with open(os.devnull, "w") as quiet:  # the server's log (stderr)
        async with stdio_client(params, errlog=quiet) as streams, ClientSession(*streams) as session:
            out["init"] = await session.initialize()
            out["tools"] = (await session.list_tools()).tools
            out["query"] = await session.call_tool("query_objects", {"text": name, "top_k": 3})
            out["locate"] = await session.call_tool("locate", {"text": name})
            object_id = out["locate"].structured_content["object_id"]
            out["render_object"] = await session.call_tool(
                "render_view", {"object_id": object_id, "width": 40, "height": 30}
            )
            out["render_pose"] = await session.call_tool("render_view", {"pose": pose, "query": name})
            out["errors"] = {
                "unknown id": await session.call_tool("render_view", {"object_id": 4242}),
                "malformed pose": await session.call_tool("render_view", {"pose": [[1.0, 0.0], [0.0, 1.0]]}),
                "non-rigid pose": await session.call_tool(
                    "render_view", {"pose": np.diag([2.0, 1.0, 1.0, 1.0]).tolist()}
                ),
                "empty text": await session.call_tool("locate", {"text": "  "}),
                "size": await session.call_tool("render_view", {"object_id": object_id, "width": 5}),
                "wrong type": await session.call_tool("query_objects", {"text": name, "top_k": "many"}),
            }
            out["after_errors"] = await session.call_tool("map_info", {})
    return out


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    scene, run_dir = build_run(tmp_path_factory)
    pose = np.array([float(x) for x in (scene / "poses.txt").read_text().splitlines()[3].split()]).reshape(4, 4)
    name, truth = known_object(scene)
    results = anyio.run(_session, run_dir, pose.tolist(), name)
    return results | {"name": name, "truth": truth}


def _png(result: Any) -> tuple[np.ndarray, dict[str, Any]]:
    assert not result.is_error, result.content
    images = [c for c in result.content if c.type == "image"]
    texts = [c for c in result.content if c.type == "text"]
    assert len(images) == 1 and images[0].mime_type == "image/png" and len(texts) == 1
    image = cv2.imdecode(np.frombuffer(base64.b64decode(images[0].data), np.uint8), cv2.IMREAD_UNCHANGED)
    assert image is not None
    return image, json.loads(texts[0].text)


def test_handshake_and_tool_list(session: dict[str, Any]) -> None:
    assert session["init"].server_info.name == "o2vmap"
    tools = {tool.name: tool for tool in session["tools"]}
    assert set(tools) == TOOLS  # no planner configured: no plan tool
    assert set(tools["render_view"].input_schema["properties"]) == {"pose", "object_id", "query", "width", "height"}
    assert tools["query_objects"].input_schema["required"] == ["text"]
    assert all(tool.description and tool.annotations.read_only_hint for tool in tools.values())


def test_query_and_locate_the_known_object(session: dict[str, Any]) -> None:
    query, where = session["query"], session["locate"]
    assert not query.is_error and not where.is_error
    results = query.structured_content["results"]
    assert json.loads(query.content[0].text) == query.structured_content
    assert 1 <= len(results) <= 3 and results[0]["rank"] == 1
    assert np.linalg.norm(np.array(results[0]["centroid"]) - session["truth"]) < 0.10
    located = where.structured_content
    assert (
        located["found"] and located["object_id"] == results[0]["id"] and located["position"] == results[0]["centroid"]
    )
    assert 0.0 < located["confidence"] <= 1.0


def test_render_view_returns_pngs(session: dict[str, Any]) -> None:
    image, info = _png(session["render_object"])
    assert image.shape == (30, 40, 3) and image.std() > 0
    assert info["mode"] == "color" and info["object_id"] == session["locate"].structured_content["object_id"]
    assert session["render_object"].structured_content == info
    relevance, info = _png(session["render_pose"])
    assert relevance.shape == (48, 64, 3) and info["mode"] == "relevance" and info["query"] == session["name"]


@pytest.mark.parametrize(
    ("case", "named"),
    [
        ("unknown id", "object_id: no instance 4242"),
        ("malformed pose", "pose: expected a 4x4 matrix"),
        ("non-rigid pose", "pose: not a rigid transform"),
        ("empty text", "text: expected a non-empty text"),
        ("size", "width:"),
        ("wrong type", "top_k"),
    ],
)
def test_bad_arguments_are_tool_errors(session: dict[str, Any], case: str, named: str) -> None:
    result = session["errors"][case]
    assert result.is_error and named in result.content[0].text, result.content[0].text


def test_the_server_survives_errors(session: dict[str, Any]) -> None:
    info = session["after_errors"]  # the last call, after all the errors
    assert not info.is_error and info.structured_content["frames"] == FRAMES
    assert info.structured_content["instances"] >= len(session["query"].structured_content["results"])


def test_missing_run_folder_fails_before_serving(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["serve-mcp", str(tmp_path / "nowhere")]) == 1
    assert "RUN_DIR" in capsys.readouterr().err
