"""``o2vmap serve-mcp``: a real MCP client session (official SDK, stdio) against the server on a tiny sim run.

One session (the server process loads the run once) makes all calls in a module fixture; the tests check them.
Each session is bounded (:data:`SESSION_TIMEOUT_S` in all, :data:`READ_TIMEOUT_S` per request) and the server's
stderr goes to a file whose tail is in the failure message, so a stalled or crashed server fails with its reason.
"""

from __future__ import annotations

import base64
import json
import os
import sys
import textwrap
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any, TextIO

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

TOOLS = {"list_objects", "query_objects", "locate", "render_view", "map_info", "annotations"}
SESSION_TIMEOUT_S = 180.0
"""Longest a whole client session may take (server start and run loading included)."""
READ_TIMEOUT_S = 120.0
"""Longest wait for one reply of the server."""
LOG_TAIL_LINES = 40
"""Lines of the server's stderr quoted when a session fails."""
NOISY_SERVER = textwrap.dedent(
    """
    import os, sys
    from o2vmap.agent import mcp_server
    from o2vmap.agent.tools import MapTools

    quiet = MapTools.list_objects

    def noisy(self):
        os.write(1, b"C-level noise on fd 1\\n")  # what a C library printing to stdout does
        print("Python noise on sys.stdout", flush=True)
        return quiet(self)

    MapTools.list_objects = noisy
    mcp_server.serve(sys.argv[1])
    """
)
"""A server (through :func:`o2vmap.agent.mcp_server.serve`) whose ``list_objects`` writes to fd 1 mid-session."""


def _server_env() -> dict[str, str]:
    """PYTHONPATH with this o2vmap's source folder first, so the child imports the same package (dev tree or install)."""
    package_root = str(Path(o2vmap.__file__).resolve().parents[1])
    paths = [package_root] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    return {"PYTHONPATH": os.pathsep.join(paths), "OMP_NUM_THREADS": "1"}


def _run_session(
    session: Callable[..., Awaitable[dict[str, Any]]], log_path: Path, args: list[str], *extra: Any
) -> dict[str, Any]:
    """Run ``session(params, errlog, *extra)`` against ``python args...``; fail with the server's stderr tail."""
    params = StdioServerParameters(command=sys.executable, args=args, env=_server_env())

    async def bounded() -> dict[str, Any]:
        with anyio.fail_after(SESSION_TIMEOUT_S), log_path.open("w") as errlog:
            return await session(params, errlog, *extra)

    try:
        return anyio.run(bounded)
    except Exception as exc:  # a timeout, a dead server, a protocol error: say why, with the server's own words
        lines = log_path.read_text(errors="replace").splitlines() if log_path.is_file() else []
        tail = "\n".join(lines[-LOG_TAIL_LINES:]) or "(empty)"
        pytest.fail(f"MCP session failed: {exc!r}\n--- server stderr, last {LOG_TAIL_LINES} lines ---\n{tail}")


async def _session(params: StdioServerParameters, errlog: TextIO, pose: list[list[float]], name: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    async with (
        stdio_client(params, errlog=errlog) as streams,
        ClientSession(*streams, read_timeout_seconds=READ_TIMEOUT_S) as session,
    ):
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
            "non-rigid pose": await session.call_tool("render_view", {"pose": np.diag([2.0, 1.0, 1.0, 1.0]).tolist()}),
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
    args = ["-m", "o2vmap.cli", "serve-mcp", str(run_dir)]
    log = tmp_path_factory.mktemp("mcp") / "server_stderr.txt"
    results = _run_session(_session, log, args, pose.tolist(), name)
    return results | {"name": name, "truth": truth, "run_dir": run_dir}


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
    assert set(tools) == TOOLS  # no planner or vision model configured: no plan or refine tool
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


async def _noisy_session(params: StdioServerParameters, errlog: TextIO) -> dict[str, Any]:
    async with (
        stdio_client(params, errlog=errlog) as streams,
        ClientSession(*streams, read_timeout_seconds=READ_TIMEOUT_S) as session,
    ):
        await session.initialize()
        first = await session.call_tool("list_objects", {})
        second = await session.call_tool("list_objects", {})  # the stream is still in step after the noise
        info = await session.call_tool("map_info", {})
    return {"first": first, "second": second, "info": info}


def test_writes_to_stdout_during_the_session_do_not_corrupt_the_protocol(
    session: dict[str, Any], tmp_path: Path
) -> None:
    script, log = tmp_path / "noisy_server.py", tmp_path / "server_stderr.txt"
    script.write_text(NOISY_SERVER)
    answers = _run_session(_noisy_session, log, [str(script), str(session["run_dir"])])
    for key in ("first", "second", "info"):
        assert not answers[key].is_error, answers[key].content
    assert answers["first"].structured_content == answers["second"].structured_content
    assert answers["first"].structured_content["count"] == answers["info"].structured_content["instances"] > 0
    errors = log.read_text()
    assert errors.count("C-level noise on fd 1") == 2 and errors.count("Python noise on sys.stdout") == 2  # on stderr
