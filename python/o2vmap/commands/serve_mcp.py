"""``o2vmap serve-mcp RUN_DIR``: serve a run folder's map to LLM agents over the Model Context Protocol (stdio).

Tools: ``list_objects``, ``query_objects``, ``locate``, ``render_view``, ``map_info``, ``annotations``; ``plan``
(the grounded tree search) when ``--planner-base-url`` and ``--planner-model`` are given; ``refine`` when a vision
model is (``--vision-base-url`` / ``--vision-model``, each defaulting to the planner's). Needs the ``mcp`` package: ``pip install 'o2vmap[agent]'``.
An MCP client starts it as a subprocess, e.g. command ``o2vmap`` with args ``["serve-mcp", "/path/to/run"]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from o2vmap.commands.planner_options import (
    add_planner_options,
    add_vision_options,
    planner_config_from_args,
    vision_config_from_args,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``o2vmap serve-mcp``."""
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="run folder written by 'o2vmap map'")
    add_planner_options(parser, prefix="planner-")
    add_vision_options(parser)


def run(args: argparse.Namespace) -> int:
    """Serve until the client closes the connection; returns the exit code."""
    try:
        from o2vmap.agent.mcp_server import serve
    except ImportError as exc:
        raise RuntimeError(f"serve-mcp needs the mcp package ({exc}); pip install 'o2vmap[agent]'") from exc
    if not args.run_dir.is_dir():
        raise FileNotFoundError(f"RUN_DIR: run folder not found: {args.run_dir}")
    planner = planner_config_from_args(args, prefix="planner-")
    serve(args.run_dir, planner, vision_config_from_args(args, planner))
    return 0
