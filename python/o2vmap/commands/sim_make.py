"""``o2vmap sim make OUT_DIR --scene NAME --frames N --seed S --size WxH [--format o2v|nerfstudio]``.

Renders a simulated scene.

The library side is :func:`o2vmap.datasets.sim.make_scene`.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from o2vmap.commands.arguments import parse_size
from o2vmap.datasets.sim_scenes import SCENES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``sim make`` arguments.

    Args:
        parser: The subcommand's parser.
    """
    scenes = "; ".join(f"{name}: {spec.description}" for name, spec in SCENES.items())
    parser.add_argument("out_dir", metavar="OUT_DIR", help="scene folder to create (with gt/)")
    parser.add_argument("--scene", default="tabletop", choices=sorted(SCENES), help=f"scene to render ({scenes})")
    parser.add_argument("--frames", type=int, default=60, help="number of frames along the camera path")
    parser.add_argument("--seed", type=int, default=0, help="seed for object placement and the path's phase")
    parser.add_argument("--size", default="320x240", metavar="WxH", help="image size WxH, both >= 8 (default 320x240)")
    parser.add_argument("--overwrite", action="store_true", help="replace OUT_DIR if it exists and is not empty")
    parser.add_argument(
        "--format",
        default="o2v",
        choices=("o2v", "nerfstudio"),
        help="folder layout: o2v (default) or nerfstudio (transforms.json; o2vmap's gt/ beside it)",
    )


def run(args: argparse.Namespace) -> int:
    """Render the scene and print where it went.

    Args:
        args: Parsed arguments.

    Returns:
        0 on success.
    """
    from o2vmap.datasets.sim import make_scene

    size = parse_size(args.size, "--size", minimum=8)
    if args.frames < 1:
        raise ValueError(f"--frames must be >= 1, got {args.frames}")
    out = Path(args.out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not args.overwrite:
        raise ValueError(f"OUT_DIR {out} exists and is not empty (pass --overwrite to replace it)")
    width, height = size
    start = time.perf_counter()
    root = make_scene(
        args.out_dir,
        args.scene,
        frames=args.frames,
        seed=args.seed,
        width=width,
        height=height,
        overwrite=args.overwrite,
        format=args.format,
    )
    elapsed = time.perf_counter() - start
    print(
        f"wrote {args.frames} frames of scene {args.scene!r} (seed {args.seed}, {width}x{height}) to {root}"
        f" in {elapsed:.1f} s ({elapsed / args.frames:.3f} s/frame)"
    )
    return 0
