"""``o2vmap plan RUN_DIR "task" --base-url URL --model M``: candidate steps of a task from an LLM, ranked by the map.

The LLM (any OpenAI-compatible chat-completions endpoint) proposes steps with key objects; each key object is
located in the run's map and the steps are ranked (see :mod:`o2vmap.agent.planner` for the scoring).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from o2vmap.commands.planner_options import add_planner_options, planner_config_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``o2vmap plan``."""
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="run folder written by 'o2vmap map'")
    parser.add_argument("task", help='the task, e.g. "put the duck on the tray"')
    add_planner_options(parser)
    parser.add_argument("--json", action="store_true", help="print the ranked plan as JSON")


def run(args: argparse.Namespace) -> int:
    """Plan the task; returns the exit code."""
    from o2vmap.agent.planner import Planner
    from o2vmap.agent.tools import MapTools

    config = planner_config_from_args(args)
    if not config.configured:
        raise ValueError("--base-url, --model: both are needed to ask an LLM for candidate steps")
    config.check()
    if not args.task.strip():
        raise ValueError("task: the task is empty")
    tools = MapTools.from_run(args.run_dir)
    result = Planner(config, tools).plan(args.task)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"task: {result['task']}  (model {result['model']})")
    for step in result["steps"]:
        found = ", ".join(f"{o['name']}{'' if o['found'] else ' (absent)'}" for o in step["objects"]) or "no objects"
        print(f"{step['rank']:>2}. [{step['score']:.3f}] {step['step']}  <- {found}")
    return 0
