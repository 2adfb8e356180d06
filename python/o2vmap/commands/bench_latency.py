"""``o2vmap bench latency``: cold and warm query latency and the viewer's time to serve (:mod:`o2vmap.bench.latency`)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the benchmark's options."""
    default = Path(os.environ.get("O2V_DATA", "/work/shared/data")) / "7scenes-kitchen"
    parser.add_argument("--run", type=Path, default=None, help="run folder (default: map --frames frames of --data)")
    parser.add_argument("--data", type=Path, default=default, help="dataset mapped without --run (7-Scenes kitchen)")
    parser.add_argument("--frames", type=int, default=30, help="frames mapped without --run (default 30)")
    parser.add_argument("--text", default="table", help='the query (default "table")')
    parser.add_argument("--repeats", type=int, default=3, help="cold query runs (the median is reported; default 3)")
    parser.add_argument("--viewer-repeats", type=int, default=1, help="viewer starts (median; default 1)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    """Run the benchmark; returns the exit code."""
    from o2vmap.bench.latency import run_latency_bench

    if not args.text.strip():
        raise ValueError("--text: the query is empty")
    say = None if args.json else (lambda text: print(text, file=sys.stderr, flush=True))
    result = run_latency_bench(
        args.run,
        text=args.text,
        repeats=args.repeats,
        viewer_repeats=args.viewer_repeats,
        frames=args.frames,
        data=args.data,
        progress=say,
    )
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key}: {value}")
    return 0
