"""``o2vmap query RUN_DIR "text"``: the instances of a saved run that best match a text query.

The run's instance annotations (``RUN_DIR/annotations.json``, :mod:`o2vmap.io.annotations`) take part through the
fusion rule of :mod:`o2vmap.semantic.annotations`; each hit says what ``matched`` (the instance or an annotation).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from o2vmap.io.run_access import load_run_for_queries


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``o2vmap query``."""
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="run folder written by 'o2vmap map'")
    parser.add_argument("text", help='the query, e.g. "teddy bear"')
    parser.add_argument("--top-k", type=int, default=5, metavar="K", help="instances to list (default 5)")
    parser.add_argument("--json", action="store_true", help="print a JSON list instead of a table")


def run(args: argparse.Namespace) -> int:
    """Answer the query; returns the exit code."""
    if args.top_k < 1:
        raise ValueError(f"--top-k: expected >= 1, got {args.top_k}")
    if not args.text.strip():
        raise ValueError("text: the query is empty")
    from o2vmap.agent.memory import AnnotationMemory

    mapper, _ = load_run_for_queries(args.run_dir)
    hits = AnnotationMemory.from_run(mapper, args.run_dir).query(args.text, top_k=args.top_k)
    if args.json:
        print(json.dumps([{"rank": r + 1} | h.to_json() for r, h in enumerate(hits)], indent=2))
        return 0
    if not hits:
        print(f"no instances in {args.run_dir}")
        return 0
    print(f"{'rank':>4} {'id':>5} {'score':>7} {'relevancy':>9}  centroid (m)")
    for r, h in enumerate(hits):
        c = ", ".join(f"{x:+.3f}" for x in h.hit.centroid)
        note = f"  annotation: {h.annotation!r}" if h.matched == "annotation" else ""
        print(f"{r + 1:>4} {h.id:>5} {h.hit.score:>7.4f} {h.relevancy:>9.4f}  ({c}){note}")
    return 0
