"""The ``o2vmap`` command line: one entry point, subcommands implemented in their own modules.

Each subcommand module exposes ``add_arguments(parser: argparse.ArgumentParser) -> None`` and
``run(args: argparse.Namespace) -> int``. Modules are imported only when their command runs (or its ``--help`` is
shown), so ``o2vmap --help`` never loads torch.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# (command words, module path, one-line help)
_COMMANDS: list[tuple[tuple[str, ...], str, str]] = [
    (("bench", "core"), "o2vmap.bench.core", "Benchmark the Rust core against its numpy references."),
    (("bench", "perception"), "o2vmap.bench.perception", "Benchmark segmenters and embedders on this machine."),
    (("bench", "field"), "o2vmap.bench.field", "Benchmark the neural field on 7-Scenes against a TSDF peer."),
    (("sim", "make"), "o2vmap.datasets.sim_cli", "Render a built-in simulated scene into an o2v scene folder."),
    (("eval",), "o2vmap.eval.cli", "Evaluate full/2d/no-voting/no-split on a scene with ground truth."),
    (("demo",), "o2vmap.demo", "Map the tabletop sim scene online, answer its queries, write a report."),
    (("map",), "o2vmap.commands.map", "Map an RGB-D dataset online into a run folder (resumable)."),
    (("query",), "o2vmap.commands.query", "List the instances of a run that best match a text query."),
    (("render",), "o2vmap.commands.render", "Render color, depth or a query's relevance from a run at a pose."),
    (("export",), "o2vmap.commands.export", "Export a run's mesh, leaf voxel points or instances (PLY / JSON)."),
    (("serve-mcp",), "o2vmap.commands.serve_mcp", "Serve a run's map to LLM agents over MCP (stdio)."),
    (("plan",), "o2vmap.commands.plan", "Plan a task with an LLM: a tree search of steps grounded in the run's map."),
    (
        ("refine",),
        "o2vmap.commands.refine",
        "Look at an object with a vision model; keep what it says as an annotation.",
    ),
    (("view",), "o2vmap.commands.view", "Browse a run in a local web viewer; type queries to recolor the map."),
]


def _build_parser(argv: Sequence[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="o2vmap", description="Online open-vocabulary 3D mapping.")
    parser.add_argument("--version", action="version", version=f"o2vmap {_version()}")
    top = parser.add_subparsers(dest="command", metavar="COMMAND")
    groups: dict[str, argparse._SubParsersAction] = {}
    wanted = [a for a in argv if not a.startswith("-")][:2]
    for words, module, help_text in _COMMANDS:
        if len(words) == 1:
            sub = top.add_parser(words[0], help=help_text, description=help_text)
        else:
            if words[0] not in groups:
                group_parser = top.add_parser(words[0], help=f"{words[0]} commands")
                groups[words[0]] = group_parser.add_subparsers(dest="subcommand", metavar="SUBCOMMAND")
            sub = groups[words[0]].add_parser(words[1], help=help_text, description=help_text)
        sub.set_defaults(_module=module)
        if list(words) == wanted[: len(words)]:
            importlib.import_module(module).add_arguments(sub)
    return parser


def _version() -> str:
    from o2vmap import __version__

    return __version__


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``o2vmap`` command line.

    Args:
        argv: Arguments without the program name; ``sys.argv[1:]`` when None.

    Returns:
        The process exit code (0 on success).
    """
    args_list = list(sys.argv[1:] if argv is None else argv)
    parser = _build_parser(args_list)
    args = parser.parse_args(args_list)
    module = getattr(args, "_module", None)
    if module is None:
        parser.print_help()
        return 2
    try:
        return int(importlib.import_module(module).run(args) or 0)
    except (ValueError, OSError, KeyError, RuntimeError) as exc:
        print(f"o2vmap: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
