"""The ``o2vmap`` command line: one entry point; every subcommand is registered here, in :data:`COMMANDS`.

Each subcommand is a module of :mod:`o2vmap.commands` exposing ``add_arguments(parser:
argparse.ArgumentParser) -> None`` and ``run(args: argparse.Namespace) -> int``; it parses its arguments and calls
the library. Modules are imported only when their command runs (or its ``--help`` is shown), so ``o2vmap --help``
never loads torch.

Errors: an expected error (bad input: a ``ValueError`` such as a bad ``--set`` value, a missing or unreadable file,
a missing optional package, out of memory, ...) is printed as one line ``o2vmap: error: ...`` and the exit code is
1; only a bug prints a traceback (set ``O2VMAP_TRACEBACK=1`` to see the traceback of an expected error too).
Usage errors found by argparse (an unknown option, a missing argument) exit with 2, as argparse does. Ctrl-C exits
with 130.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

COMMANDS: list[tuple[tuple[str, ...], str, str]] = [
    (("bench", "core"), "o2vmap.commands.bench_core", "Benchmark the Rust core against its numpy references."),
    (
        ("bench", "perception"),
        "o2vmap.commands.bench_perception",
        "Benchmark segmenters and embedders on this machine.",
    ),
    (
        ("bench", "field"),
        "o2vmap.commands.bench_field",
        "Benchmark the neural field on 7-Scenes against a TSDF peer.",
    ),
    (
        ("bench", "memory"),
        "o2vmap.commands.bench_memory",
        "Measure peak memory and run-folder size of a long o2vmap map run.",
    ),
    (
        ("bench", "latency"),
        "o2vmap.commands.bench_latency",
        "Measure cold and warm query latency and the viewer's time to serve.",
    ),
    (
        ("bench", "scale"),
        "o2vmap.commands.bench_scale",
        "Benchmark perception on the thread executor vs Ray actors, and many scenes serial vs Ray.",
    ),
    (
        ("bench", "online"),
        "o2vmap.commands.bench_online",
        "Benchmark online mapping: the previous and the current cpu preset on the same frames.",
    ),
    (("sim", "make"), "o2vmap.commands.sim_make", "Render a built-in simulated scene into an o2v scene folder."),
    (("eval",), "o2vmap.commands.eval", "Evaluate full/2d/no-voting/no-split on a scene with ground truth."),
    (("eval-3d",), "o2vmap.commands.eval3d", "Score a run with the public 3D protocol (Replica, ScanNet, custom)."),
    (("demo",), "o2vmap.commands.demo", "Map the tabletop sim scene online, answer its queries, write a report."),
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
"""Every subcommand: (command words, module under :mod:`o2vmap.commands`, one-line help)."""

EXPECTED_ERRORS: tuple[type[BaseException], ...] = (
    ValueError,
    OSError,
    KeyError,
    RuntimeError,
    ImportError,
    MemoryError,
)
"""Exceptions that report bad input or a bad environment (one ``o2vmap: error:`` line, exit 1), not a bug.
``ValueError`` covers the config checks (:class:`o2vmap.config_schema.ConfigError`), the dataset readers'
``DatasetError`` and the run folders' ``RunFolderError``; ``OSError`` missing or unwritable files."""


def _build_parser(argv: Sequence[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="o2vmap", description="Online open-vocabulary 3D mapping.")
    parser.add_argument("--version", action="version", version=f"o2vmap {_version()}")
    top = parser.add_subparsers(dest="command", metavar="COMMAND")
    groups: dict[str, argparse._SubParsersAction] = {}
    wanted = [a for a in argv if not a.startswith("-")][:2]
    for words, module, help_text in COMMANDS:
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


def error_line(exc: BaseException) -> str:
    """The one-line message of an expected error: ``o2vmap: error: <what>``.

    A ``KeyError`` shows its text without quotes, a ``MemoryError`` says it ran out of memory, a missing module
    names it; line breaks inside a message are joined.
    """
    if isinstance(exc, KeyError) and len(exc.args) == 1 and isinstance(exc.args[0], str):
        text = exc.args[0]
    elif isinstance(exc, MemoryError):
        text = f"out of memory{': ' + str(exc) if str(exc) else ''} (ask for less: a smaller size or fewer frames)"
    elif isinstance(exc, ModuleNotFoundError):
        text = (
            f"{exc} (an optional package is missing; see the extras in pyproject.toml, e.g. pip install 'o2vmap[all]')"
        )
    else:
        text = str(exc) or type(exc).__name__
    return "o2vmap: error: " + " ".join(text.split())


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``o2vmap`` command line.

    Args:
        argv: Arguments without the program name; ``sys.argv[1:]`` when None.

    Returns:
        The process exit code: 0 on success, 1 on an expected error (printed as one ``o2vmap: error:`` line),
        130 on Ctrl-C. argparse exits with 2 on a usage error.
    """
    args_list = list(sys.argv[1:] if argv is None else argv)
    try:
        parser = _build_parser(args_list)
        args = parser.parse_args(args_list)
        module = getattr(args, "_module", None)
        if module is None:
            parser.print_help()
            return 2
        return int(importlib.import_module(module).run(args) or 0)
    except KeyboardInterrupt:
        print("o2vmap: interrupted", file=sys.stderr)
        return 130
    except EXPECTED_ERRORS as exc:
        if os.environ.get("O2VMAP_TRACEBACK"):
            raise
        print(error_line(exc), file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
