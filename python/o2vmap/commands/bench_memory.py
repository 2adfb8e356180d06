"""``o2vmap bench memory``: peak resident memory and run-folder size of a long ``o2vmap map`` (:mod:`o2vmap.bench.memory`)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from o2vmap.commands.arguments import add_set_option


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the benchmark's options."""
    default = Path(os.environ.get("O2V_DATA", "/work/shared/data")) / "7scenes-kitchen"
    parser.add_argument("--data", type=Path, default=default, help="dataset folder (default: the 7-Scenes kitchen)")
    parser.add_argument("--frames", type=int, default=1000, help="map the first N frames (default 1000)")
    parser.add_argument(
        "--preset", default="cpu", choices=("cpu", "paper", "default"), help="o2vmap map --preset (default cpu)"
    )
    add_set_option(parser, "passed to o2vmap map")
    parser.add_argument("--save-every", type=int, default=50, metavar="N", help="o2vmap map --save-every (50)")
    parser.add_argument("--keep", type=Path, default=None, help="write the run folder here and keep it")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    """Run the benchmark; returns the exit code."""
    from o2vmap.bench.memory import MemoryBenchOptions, run_memory_bench

    if args.save_every < 0:
        raise ValueError(f"--save-every: expected >= 0, got {args.save_every}")
    if args.keep is not None and args.keep.exists():
        raise ValueError(f"--keep: {args.keep} exists; choose a new folder")
    options = MemoryBenchOptions(
        data=args.data,
        frames=args.frames,
        preset=args.preset,
        overrides=list(args.overrides),
        save_every=args.save_every,
        keep=args.keep,
    )
    say = None if args.json else (lambda text: print(text, file=sys.stderr, flush=True))
    result = run_memory_bench(options, progress=say)
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key}: {value}")
    return 0
