"""``o2vmap plan RUN_DIR "task" --base-url URL --model M``: a grounded tree search of the task's steps over the map.

An LLM (any OpenAI-compatible chat-completions endpoint) rolls the task out as a tree of steps; each step's key
objects are located in the run's map, steps with an absent object are pruned (and the absence fed back), ``--beam``
children are kept per node, to ``--depth`` steps, with at most ``--budget`` calls (see
:mod:`o2vmap.agent.tree_search`). Refinements the LLM asks for (looking at an object with a vision model) are
stored as annotations in the run folder (``--no-refine``: none are made). ``--out PLAN.json`` writes ``{"plan",
"tree", "llm_calls", ...}``; the plan is printed.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from o2vmap.commands.planner_options import (
    add_planner_options,
    add_vision_options,
    planner_config_from_args,
    vision_config_from_args,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``o2vmap plan``."""
    from o2vmap.agent.tree_search import SearchConfig

    defaults = SearchConfig()
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="run folder written by 'o2vmap map'")
    parser.add_argument("task", help='the task, e.g. "put the duck on the tray"')
    add_planner_options(parser)
    add_vision_options(parser)
    parser.add_argument("--depth", type=int, default=defaults.depth, metavar="D", help="most steps (default 3)")
    parser.add_argument(
        "--beam", type=int, default=defaults.beam, metavar="K", help="children kept per node (default 2)"
    )
    parser.add_argument(
        "--budget",
        type=int,
        default=None,
        metavar="B",
        help="most endpoint calls, expansions and refinements together (default: one per node of the full tree, "
        "plus 2)",
    )
    parser.add_argument("--no-refine", action="store_true", help="make no refinement (nothing is written to RUN_DIR)")
    parser.add_argument("--out", type=Path, default=None, metavar="PLAN.json", help="write the plan and its tree")
    parser.add_argument("--json", action="store_true", help="print the whole result as JSON")


def run(args: argparse.Namespace) -> int:
    """Search the plan; returns the exit code."""
    from o2vmap.agent.tools import MapTools
    from o2vmap.agent.tree_search import SearchConfig, TreeSearch
    from o2vmap.io.atomic import atomic_write_json

    config = planner_config_from_args(args)
    if not config.configured:
        raise ValueError("--base-url, --model: both are needed to ask an LLM for candidate steps")
    config.check()
    if not args.task.strip():
        raise ValueError("task: the task is empty")
    search = SearchConfig(depth=args.depth, beam=args.beam, budget=args.budget)
    try:
        search.check()
    except ValueError as exc:
        raise ValueError(f"--{exc}") from exc
    vision = None if args.no_refine else vision_config_from_args(args, config)
    if vision is not None:
        vision.check()
    if args.out is not None and not args.out.parent.is_dir():
        raise FileNotFoundError(f"--out: folder not found: {args.out.parent}")
    tools = MapTools.from_run(args.run_dir)
    result = TreeSearch(config, tools, search, vision=vision).search(args.task)
    if args.out is not None:
        atomic_write_json(args.out, result)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"task: {result['task']}  (model {result['model']}, {result['llm_calls']} calls)")
    for i, step in enumerate(result["plan"]):
        objects = ", ".join(f"{o['text']} -> #{o['id']}" + ("" if o["found"] else " (absent)") for o in step["objects"])
        print(f"{i + 1:>2}. [{step['score']:.3f}] {step['step']}  <- {objects or 'no objects'}")
    if not result["plan"]:
        print("  no step was grounded in the map")
    print(f"  {'done' if result['done'] else 'not marked done by the LLM'}; pruned: {_pruned(result['tree'])}")
    if args.out is not None:
        print(f"  plan and tree: {args.out}")
    return 0


def _pruned(tree: dict) -> str:
    """``"n (absent objects), m beyond the beam"`` over the tree."""
    counts = {"pruned": 0, "beyond_beam": 0}
    stack = [tree]
    while stack:
        node = stack.pop()
        if node["status"] in counts:
            counts[node["status"]] += 1
        stack.extend(node["children"])
    return f"{counts['pruned']} (absent or no objects), {counts['beyond_beam']} beyond the beam"
