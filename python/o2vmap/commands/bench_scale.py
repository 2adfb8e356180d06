"""``o2vmap bench scale``: perception on the thread executor vs 1 and 2 Ray actors; many scenes serial vs Ray.

See :mod:`o2vmap.bench.scale`. ``--json`` prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the benchmark's options."""
    from o2vmap.perception.registry import EMBEDDERS, SEGMENTERS

    parser.add_argument("--json", action="store_true", help="print only the JSON result")
    parser.add_argument(
        "--data", type=Path, default=None, help="scene of the perception frames (default: 7-Scenes kitchen in O2V_DATA)"
    )
    parser.add_argument("--frames", type=int, default=8, help="timed perception frames per pass (default 8)")
    parser.add_argument("--repeats", type=int, default=2, help="timed passes per executor, the best counts (2)")
    parser.add_argument("--segmenter", default=None, choices=SEGMENTERS, help="segmenter (default: the cpu preset's)")
    parser.add_argument("--embedder", default=None, choices=EMBEDDERS, help="embedder (default: the cpu preset's)")
    parser.add_argument("--scenes", type=int, default=2, help="simulated scenes of the many-scene part (0: skip)")
    parser.add_argument("--scene-frames", type=int, default=60, help="frames of each simulated scene (default 60)")
    parser.add_argument("--scene-size", default="320x240", metavar="WxH", help="simulated frame size (320x240)")
    parser.add_argument("--ray", default=None, metavar="ADDRESS", help="Ray cluster (default: a local one)")


def run(args: argparse.Namespace) -> int:
    """Run the benchmark; prints the JSON result (with a line per stage on stderr unless ``--json``)."""
    from o2vmap.bench.scale import ScaleOptions, run_scale_bench
    from o2vmap.commands.arguments import parse_size

    size = parse_size(args.scene_size, "--scene-size", minimum=8) or (320, 240)
    options = ScaleOptions(
        data=args.data,
        frames=args.frames,
        repeats=args.repeats,
        segmenter=args.segmenter,
        embedder=args.embedder,
        scenes=args.scenes,
        scene_frames=args.scene_frames,
        scene_size=size,
        ray_address=args.ray,
        progress=(lambda line: None) if args.json else (lambda line: print(line, file=sys.stderr, flush=True)),
    )
    result = run_scale_bench(options)
    print(json.dumps(result, indent=None if args.json else 2))
    return 0
