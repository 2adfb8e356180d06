"""``o2vmap render RUN_DIR (--frame I | --pose FILE) --out PNG``: render a view of a saved run.

Without ``--query``: the neural field's color (``--mode color``, default) or depth (``--mode depth``: 16-bit PNG,
millimetres, 0 = nothing hit). With ``--query``: the relevance image in a colormap (``--raw``: 8-bit gray).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from o2vmap.commands.arguments import parse_size
from o2vmap.commands.common import read_pose_file
from o2vmap.io.run_access import load_run_for_queries, open_run_dataset

MAX_SIDE = 8192
"""Largest rendered image side, pixels (``--size``, and the run's camera when no ``--size`` is given)."""
MAX_PIXELS = 4096 * 4096
"""Largest rendered image area, pixels (16.8 Mpx: a few GB while rendering). The MCP server's cap
(:data:`o2vmap.agent.arguments.MAX_PIXELS`, 640x480) bounds an agent's wait; this one bounds a user's memory."""


def check_render_size(width: int, height: int, name: str) -> None:
    """Refuse a render size above :data:`MAX_SIDE` per side or :data:`MAX_PIXELS` in all (ValueError naming it)."""
    if width > MAX_SIDE or height > MAX_SIDE or width * height > MAX_PIXELS:
        raise ValueError(
            f"{name}: {width}x{height} is above the render cap (sides <= {MAX_SIDE}, at most {MAX_PIXELS:,} pixels "
            "= 4096x4096)"
        )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``o2vmap render``."""
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="run folder written by 'o2vmap map'")
    view = parser.add_mutually_exclusive_group(required=True)
    view.add_argument("--frame", type=int, metavar="I", help="use the pose of frame I of the run's dataset")
    view.add_argument("--pose", type=Path, metavar="FILE", help="4x4 camera-to-world pose (16 numbers, OpenCV)")
    parser.add_argument("--query", default=None, metavar="TEXT", help="render the relevance of this text")
    parser.add_argument("--mode", choices=("color", "depth"), default="color", help="without --query: what to render")
    parser.add_argument(
        "--size", default=None, metavar="WxH", help=f"image size (default: the dataset's; sides <= {MAX_SIDE})"
    )
    parser.add_argument("--raw", action="store_true", help="with --query: 8-bit gray relevance instead of a colormap")
    parser.add_argument("--out", required=True, type=Path, help="PNG file to write")


def run(args: argparse.Namespace) -> int:
    """Render the view; returns the exit code."""
    import cv2

    from o2vmap.geometry import Intrinsics, check_pose, view_intrinsics
    from o2vmap.io.atomic import atomic_write_bytes
    from o2vmap.io.ply import colormap

    if args.out.suffix.lower() != ".png":
        raise ValueError(f"--out: expected a .png file, got {args.out}")
    size = parse_size(args.size, "--size")
    if size is not None:
        check_render_size(*size, "--size")
    if args.pose is not None:  # checked before the run is loaded: a pose that is not rigid is refused
        pose = check_pose(read_pose_file(args.pose), f"--pose {args.pose}")
    mapper, info = load_run_for_queries(args.run_dir)
    if args.frame is not None:
        dataset = open_run_dataset(info)
        if not -len(dataset) <= args.frame < len(dataset):
            raise ValueError(f"--frame: {args.frame} out of range (the dataset has {len(dataset)} frames)")
        pose = check_pose(dataset.poses[args.frame], f"--frame {args.frame}: pose")
    ri = info.run.get("intrinsics")
    if not ri:
        raise ValueError(f"{args.run_dir}: the run records no intrinsics")
    intr = Intrinsics(**{k: ri[k] for k in ("width", "height", "fx", "fy", "cx", "cy")})
    if size is not None:
        intr = view_intrinsics(intr, *size)  # one focal scale (no stretching), centered crop
    check_render_size(intr.width, intr.height, "--size" if size is not None else f"{args.run_dir}: the run's camera")
    if args.query is not None:
        rel = mapper.render_relevance(args.query, pose, intr)
        if args.raw:
            image = (np.clip(rel, 0, 1) * 255).round().astype(np.uint8)
        else:
            image = colormap(rel.ravel()).reshape(*rel.shape, 3)[..., ::-1]
    else:
        if mapper.trainer is None:
            raise ValueError(f"{args.run_dir}: the run has no neural field (field.enabled = false); pass --query")
        view = mapper.trainer.render(pose, intr.matrix(), intr.width, intr.height)
        if args.mode == "depth":
            image = np.clip(np.nan_to_num(view.depth) * 1000.0, 0, 65535).round().astype(np.uint16)
            image[view.accumulation <= 0] = 0
        else:
            image = (np.clip(view.color, 0, 1) * 255).round().astype(np.uint8)[..., ::-1]
    ok, png = cv2.imencode(".png", np.ascontiguousarray(image))
    if not ok:
        raise RuntimeError(f"--out: PNG encoding failed for {args.out}")
    atomic_write_bytes(args.out, png.tobytes())
    print(f"wrote {args.out} ({intr.width}x{intr.height})")
    return 0
