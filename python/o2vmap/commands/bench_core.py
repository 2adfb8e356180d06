"""``o2vmap bench core``: each core operation timed in Rust and in its numpy reference (:mod:`o2vmap.bench.core`)."""

from __future__ import annotations

import argparse
import json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``o2vmap bench core``."""
    from o2vmap.bench.core import CASES, REPORTS

    parser.add_argument("--json", action="store_true", help="print only the JSON result")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per implementation (median is reported)")
    parser.add_argument("--only", default="", help="comma-separated subset of cases: " + ", ".join([*CASES, *REPORTS]))
    parser.add_argument("--seed", type=int, default=0, help="random seed of the generated data")


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and print JSON ``{op: {rust_ms, reference_ms, ratio, ...}}``; returns the exit code."""
    from o2vmap.bench.core import CASES, REPORTS, below_bars, run_cases

    names = [n.strip() for n in args.only.split(",") if n.strip()] if args.only else [*CASES, *REPORTS]
    unknown = [n for n in names if n not in CASES and n not in REPORTS]
    if unknown:
        raise ValueError(f"--only: unknown case(s) {unknown}; expected some of {[*CASES, *REPORTS]}")
    if args.repeats < 1:
        raise ValueError(f"--repeats: expected >= 1, got {args.repeats}")
    results = run_cases(names, args.repeats, args.seed, progress=None if args.json else print)
    print(json.dumps(results, indent=None if args.json else 2))
    missed = below_bars(results)
    if missed and not args.json:
        print(f"below the bar: {missed}")
    return 0
