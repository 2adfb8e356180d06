"""The Model Context Protocol server of a run folder: the thin MCP layer over :class:`~o2vmap.agent.tools.MapTools`.

Uses the official ``mcp`` SDK (``pip install 'o2vmap[agent]'``) over stdio. The run is loaded once when the server
starts; tool calls are serialised by :class:`MapTools`. A bad argument or a failing call returns an MCP tool error
(``isError``) whose text names the argument; the server keeps running.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
from collections.abc import Callable, Iterator
from typing import Annotated, Any, TypeVar

from mcp.server import MCPServer
from mcp.server.mcpserver import Image
from mcp.server.mcpserver.exceptions import ToolError
from mcp.types import CallToolResult, TextContent, ToolAnnotations
from pydantic import Field

from o2vmap.agent.chat import chat_completion
from o2vmap.agent.planner import Planner, PlannerConfig
from o2vmap.agent.refine import Refiner
from o2vmap.agent.tools import MapTools
from o2vmap.agent.tree_search import SearchConfig, TreeSearch

SERVER_NAME = "o2vmap"
"""The server's name in the MCP handshake."""
INSTRUCTIONS = (
    "Tools over an open-vocabulary 3D map of a scene (o2vmap). Coordinates are world meters; poses are 4x4 "
    "camera-to-world matrices, OpenCV camera (x right, y down, z forward). Use query_objects or locate to find "
    "objects by free text, list_objects for everything mapped, render_view to see a viewpoint or an object "
    "(color, or a query's relevance with red = relevant), map_info for what the map holds, annotations for what was "
    "learned by looking at objects (refine, when a vision model is configured: it renders an object's view, asks the "
    "model what it shows and keeps the answer, which later queries see)."
)
_READ_ONLY = ToolAnnotations(read_only_hint=True, destructive_hint=False, idempotent_hint=True, open_world_hint=False)
T = TypeVar("T")


def build_server(tools: MapTools, planner: Planner | None = None, vision: PlannerConfig | None = None) -> MCPServer:
    """The MCP server exposing ``tools``, ``plan`` when a configured planner is given, ``refine`` with a vision model.

    Args:
        tools: The loaded map's tools.
        planner: A planner with a configured endpoint; None (or unconfigured): no ``plan`` tool.
        vision: The vision endpoint of ``refine`` (and of the tree search's refinements); None (or unconfigured):
            no ``refine`` tool, and ``plan`` makes no refinement.

    Returns:
        The server (call ``.run("stdio")``).
    """
    from o2vmap import __version__

    server = MCPServer(SERVER_NAME, instructions=INSTRUCTIONS, version=__version__)

    @server.tool(annotations=_READ_ONLY)
    def list_objects() -> dict[str, Any]:
        """All object instances of the map: id, centroid, box (extent_min/max, size), point count, frames seen."""
        return _call(tools.list_objects)

    @server.tool(annotations=_READ_ONLY)
    def query_objects(
        text: Annotated[str, Field(description='What to look for, free text, e.g. "teddy bear".')],
        top_k: Annotated[int, Field(description="How many instances to return (1-100).")] = 5,
    ) -> dict[str, Any]:
        """Instances that best match a text, best first: score (cosine), relevancy, confidence, centroid, box."""
        return _call(tools.query_objects, text, top_k)

    @server.tool(annotations=_READ_ONLY)
    def locate(text: Annotated[str, Field(description="What to locate, free text.")]) -> dict[str, Any]:
        """Best 3D position (meters) of a text and a confidence in [0, 1].

        The position is the best-matching instance's centroid; confidence = clip(2 * (relevancy - 0.5), 0, 1) from
        its LERF relevancy against the negatives object/things/stuff/texture (0 = no better than them).
        ``found`` is false ("not found") when the map has no instance or none beats the negatives.
        """
        return _call(tools.locate, text)

    @server.tool(annotations=_READ_ONLY)
    def render_view(
        pose: Annotated[
            list[list[float]] | list[float] | None,
            Field(description="4x4 camera-to-world pose (OpenCV camera: x right, y down, z forward), rows of numbers."),
        ] = None,
        object_id: Annotated[
            int | None, Field(description="Instance id to look at (instead of pose); the camera frames it.")
        ] = None,
        query: Annotated[
            str | None, Field(description="Render this text's relevance (colormap, red = high) instead of color.")
        ] = None,
        width: Annotated[int | None, Field(description="Image width in pixels (8-1024).")] = None,
        height: Annotated[int | None, Field(description="Image height in pixels (8-1024).")] = None,
    ) -> CallToolResult:
        """Render a PNG view of the map from a pose or looking at an object; color, or a query's relevance.

        Give exactly one of pose / object_id. Default size: the run's camera (at most 640x480 pixels in all).
        The text part of the answer gives the pose used.
        """
        view = _call(tools.render_view, pose, object_id, query, width, height)
        return CallToolResult(
            content=[
                Image(data=view.png, format="png").to_image_content(),
                TextContent(type="text", text=json.dumps(view.info)),
            ],
            structured_content=view.info,
        )

    @server.tool(annotations=_READ_ONLY)
    def map_info() -> dict[str, Any]:
        """What the map holds: frames, voxels, leaves, instances, embedder/segmenter, config essentials, camera."""
        return _call(tools.map_info)

    @server.tool(annotations=_READ_ONLY)
    def annotations(
        object_id: Annotated[int | None, Field(description="Instance id; omit for every instance's.")] = None,
    ) -> dict[str, Any]:
        """What was learned by looking at objects (refine): text, time, view pose and source per annotation."""
        return _call(tools.annotations, object_id)

    seeing = vision if vision is not None and vision.configured else None
    chat = planner.chat if planner is not None else chat_completion
    writes = ToolAnnotations(read_only_hint=False, destructive_hint=False, idempotent_hint=False, open_world_hint=True)
    if planner is not None and planner.config.configured:
        planner_config = planner.config

        @server.tool(annotations=writes)
        def plan(
            task: Annotated[str, Field(description="The task, e.g. 'put the duck on the tray'.")],
            depth: Annotated[int, Field(description="Most steps of the plan (1-10).")] = 3,
            beam: Annotated[int, Field(description="Grounded candidate steps kept per node (1-10).")] = 2,
            budget: Annotated[
                int | None, Field(description="Most LLM calls, refinements included (default: the full tree's).")
            ] = None,
        ) -> dict[str, Any]:
            """Plan a task by a grounded tree search: an LLM proposes next steps, the map locates their key objects.

            Steps naming an object the map does not have are pruned (and the LLM told, with the nearest instances);
            the beam best grounded steps per node are expanded best-first to depth, within budget calls. Returns the
            plan (steps with their objects' instance ids, centroids, relevancies), the tree with each node's score
            and why it was pruned, and llm_calls.
            """
            config = SearchConfig(depth=depth, beam=beam, budget=budget)
            return _call(TreeSearch(planner_config, tools, config, vision=seeing, chat=chat).search, task)

    if seeing is not None:
        refiner = Refiner(seeing, tools, chat=chat)

        @server.tool(annotations=writes)
        def refine(
            object_id: Annotated[int | None, Field(description="Instance id to look at (or give text).")] = None,
            text: Annotated[str | None, Field(description="What to locate and look at (or give object_id).")] = None,
            question: Annotated[str | None, Field(description="What to find out (default: a description).")] = None,
        ) -> dict[str, Any]:
            """Look at an object: render its view from the map, ask the vision model, keep the answer.

            The answer is stored as an annotation of the instance (text, text embedding, view pose, time) in the run
            folder; later query_objects / locate calls see it (matched = "annotation").
            """
            return _call(refiner.refine, object_id, text, question)

    return server


def serve(
    run_dir: str | os.PathLike[str],
    planner_config: PlannerConfig | None = None,
    vision_config: PlannerConfig | None = None,
) -> None:
    """Load a run folder once and serve it over stdio until the client disconnects.

    Stdout carries the protocol, so nothing else may reach file descriptor 1. While loading, fd 1 and
    ``sys.stdout`` point at stderr (:func:`_stdout_to_stderr`). While serving, the SDK's ``stdio_server`` (mcp 2.3.0,
    the pinned version) does the same for the whole session: it writes the protocol to a private duplicate of the
    original stdout and points fd 1 at stderr (and fd 0 at the null device) until the session ends, so a later
    C-level or Python print goes to stderr too (``tests/test_mcp_server.py`` checks both, through this function).

    Args:
        run_dir: The run folder.
        planner_config: The planner's endpoint (``plan``); None or unconfigured: no ``plan`` tool.
        vision_config: The vision model's endpoint (``refine``); None or unconfigured: no ``refine`` tool.

    Raises:
        o2vmap.io.run_folder.RunFolderError: A missing, corrupt or other-version run folder.
        ValueError: A planner or vision config value out of range.
    """
    for config in (planner_config, vision_config):
        if config is not None and config.configured:
            config.check()
    with _stdout_to_stderr():
        tools = MapTools.from_run(run_dir)
    planner = Planner(planner_config, tools) if planner_config is not None and planner_config.configured else None
    build_server(tools, planner, vision_config).run("stdio")


def _call(function: Callable[..., T], *args: Any) -> T:
    """Run a tool function; expected failures become an MCP tool error carrying their message."""
    try:
        return function(*args)
    except (ValueError, KeyError, TypeError, RuntimeError, OSError) as exc:
        raise ToolError(str(exc)) from exc


@contextlib.contextmanager
def _stdout_to_stderr() -> Iterator[None]:
    """Send file descriptor 1 and ``sys.stdout`` to stderr for the duration (C-level prints included)."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        with contextlib.redirect_stdout(sys.stderr):
            yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
