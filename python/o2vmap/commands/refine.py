"""``o2vmap refine RUN_DIR --object-id N | --text T --base-url URL --model M``: look at an object, keep what is seen.

Renders the instance's view from the map, asks a vision-capable model (any OpenAI-compatible endpoint) about it and
stores the answer as an annotation of the instance in ``RUN_DIR/annotations.json`` (see
:mod:`o2vmap.agent.refine`); later queries see it. ``--list`` prints the run's annotations (no endpoint needed).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from o2vmap.commands.planner_options import add_planner_options, planner_config_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``o2vmap refine``."""
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="run folder written by 'o2vmap map'")
    target = parser.add_mutually_exclusive_group(required=True)
    target.add_argument("--object-id", type=int, default=None, metavar="N", help="instance to look at")
    target.add_argument("--text", default=None, metavar="T", help="what to locate and look at, e.g. 'wall display'")
    target.add_argument("--list", action="store_true", help="print the run's annotations and exit")
    parser.add_argument("--question", default=None, metavar="Q", help="what to find out (default: a description)")
    parser.add_argument("--width", type=int, default=None, metavar="W", help="view width (default: the camera's)")
    parser.add_argument("--height", type=int, default=None, metavar="H", help="view height (default: from --width)")
    add_planner_options(parser)
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def run(args: argparse.Namespace) -> int:
    """Refine (or list); returns the exit code."""
    from o2vmap.agent.refine import Refiner
    from o2vmap.agent.tools import MapTools

    if args.list:
        tools = MapTools.from_run(args.run_dir)
        listed = tools.annotations()
        if args.json:
            print(json.dumps(listed, indent=2))
        else:
            for a in listed["annotations"]:
                print(f"#{a['object_id']:>4}  {a['time']}  {a['text']}")
            print(
                f"{listed['count']} annotations" + (f" (unusable file: {listed['error']})" if "error" in listed else "")
            )
        return 0
    config = planner_config_from_args(args)
    if not config.configured:
        raise ValueError("--base-url, --model: both are needed to ask a vision model about the view")
    config.check()
    tools = MapTools.from_run(args.run_dir)
    result = Refiner(config, tools).refine(
        object_id=args.object_id, text=args.text, question=args.question, width=args.width, height=args.height
    )
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        where = "" if result["located"] is None else f" (found for {result['located']['query']!r})"
        print(f"instance {result['object_id']}{where}: {result['text']}")
        print(f"  kept in {tools.memory.run_dir / 'annotations.json'}" if result["persisted"] else "  not persisted")
    return 0
