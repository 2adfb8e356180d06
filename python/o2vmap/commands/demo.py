"""``o2vmap demo --out DIR``: the arguments of :func:`o2vmap.demo.run_demo` and its short table.

Progress (one line per stage and per mapped frame) goes to stderr unless ``--quiet``; the table, the note on the
embedder that ran and the paths of ``report.json``, ``report.md`` and the summary images go to stdout.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from o2vmap.commands.arguments import add_set_option, parse_size
from o2vmap.commands.planner_options import add_planner_options, planner_config_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the demo's options."""
    from o2vmap.perception.registry import EMBEDDERS, SEGMENTERS

    parser.add_argument("--out", required=True, type=Path, help="output folder (created; reused if present)")
    parser.add_argument("--frames", type=int, default=40, help="frames of the camera path (default 40)")
    parser.add_argument("--size", default="320x240", help="image size WxH, both >= 8 (default 320x240)")
    parser.add_argument("--seed", type=int, default=0, help="scene seed (placement, path phase)")
    parser.add_argument("--preset", default="cpu", choices=("cpu", "paper"), help="MapperConfig preset")
    parser.add_argument(
        "--segmenter", default=None, choices=SEGMENTERS, help="override the preset's segmenter (e.g. gt)"
    )
    parser.add_argument(
        "--embedder", default=None, choices=EMBEDDERS, help="override the preset's embedder (e.g. oracle)"
    )
    parser.add_argument("--semantic-every", type=int, default=None, help="override the preset's semantic_every")
    parser.add_argument("--eval-every", type=int, default=5, help="evaluate the IoU on every N-th frame")
    parser.add_argument("--render-size", default="160x120", help="size WxH of the relevance PNGs, both >= 8")
    parser.add_argument("--no-field", action="store_true", help="semantic-only map (no field, no mesh)")
    add_set_option(parser, "e.g. --set perception.embedders.clip.download=true lets --embedder clip fetch its weights")
    parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    add_planner_options(parser, prefix="agent-")  # the agent's endpoint: a transcript in DIR/agent/ when given
    parser.add_argument("--agent-task", default=None, help="the agent's task (default: a query object to the tray)")


def run(args: argparse.Namespace) -> int:
    """Run the demo, print a short table; returns the exit code."""
    from o2vmap.demo import run_demo

    size = parse_size(args.size, "--size", minimum=8)
    render_size = parse_size(args.render_size, "--render-size", minimum=8)
    if args.frames < 1:
        raise ValueError(f"--frames: expected >= 1, got {args.frames}")
    if args.eval_every < 1:
        raise ValueError(f"--eval-every: expected >= 1, got {args.eval_every}")
    if args.semantic_every is not None and args.semantic_every < 1:
        raise ValueError(f"--semantic-every: expected >= 1, got {args.semantic_every}")
    assert size is not None and render_size is not None
    agent = planner_config_from_args(args, prefix="agent-") if args.agent_base_url else None
    report = run_demo(
        args.out,
        frames=args.frames,
        size=size,
        seed=args.seed,
        preset=args.preset,
        segmenter=args.segmenter,
        embedder=args.embedder,
        semantic_every=args.semantic_every,
        eval_every=args.eval_every,
        render_size=render_size,
        field=not args.no_field,
        agent=agent,
        agent_task=args.agent_task,
        overrides=args.overrides,
        progress=None if args.quiet else lambda line: print(f"o2vmap demo: {line}", file=sys.stderr, flush=True),
    )
    print(
        f"o2vmap demo: {report['mapping']['frames']} frames at {report['fps']:.2f} fps "
        f"({report['segmenter']} + {report['embedder']}); {len(report['instances'])} instances"
    )
    for text, iou in report["per_query_iou"].items():
        print(f"  {text:<20} IoU {'n/a' if iou is None else f'{iou:.3f}'}")
    if report["note"]:
        print(f"  note: {report['note']}")
    out = Path(args.out)
    print(f"  report: {out / 'report.json'}, {out / 'report.md'} ({report['seconds']['total']:.1f} s)")
    print(f"  summary images (RGB | relevance | ground truth): {out / 'summary'}")
    if "agent" in report:
        agent_report = report["agent"]
        print(
            f"  agent: {agent_report['task']!r}: {len(agent_report['plan'])} steps, {agent_report['llm_calls']} calls, "
            f"{agent_report['transcript']}"
        )
        if agent_report["error"]:
            print(f"o2vmap: error: agent: {agent_report['error']}", file=sys.stderr)
            return 1
    return 0
