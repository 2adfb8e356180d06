"""``o2vmap bench field``: the neural field on 7-Scenes kitchen frames against a TSDF peer (:mod:`o2vmap.bench.field`).

``--set`` keys are dotted from the MapperConfig root like every command's (``--set
field.sampling.n_stratified=12``); only ``field.*`` settings apply (the benchmark maps with the field alone).
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

from o2vmap.commands.arguments import add_set_option


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the benchmark's options."""
    default = Path(os.environ.get("O2V_DATA", "/work/shared/data")) / "7scenes-kitchen"
    parser.add_argument("--data", type=Path, default=default, help="7-Scenes folder (frame-XXXXXX.*)")
    parser.add_argument("--frames", type=int, default=100, help="map among frames 0 .. frames-1")
    parser.add_argument("--stride", type=int, default=2, help="map every stride-th frame")
    parser.add_argument("--heldout-first", type=int, default=101, help="first held-out frame")
    parser.add_argument("--heldout", type=int, default=10, help="number of held-out frames")
    parser.add_argument("--eval-scale", type=int, default=4, help="render held-out views at 1/scale resolution")
    parser.add_argument("--iters", type=int, default=None, help="Adam steps per frame (default: the preset)")
    parser.add_argument("--rays", type=int, default=None, help="rays per step (default: the preset)")
    parser.add_argument("--device", default=None, help="torch device (default: field.device, cpu)")
    add_set_option(parser, "only field.* settings apply here (e.g. --set field.color_grid.levels=3)")
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch and core threads (default: every core this process may run on; the field runs alone here)",
    )
    parser.add_argument("--no-tsdf", action="store_true", help="skip the Open3D TSDF peer")
    parser.add_argument(
        "--no-register-color",
        action="store_true",
        help="use the color images as stored (raw 7-Scenes color is not registered to depth; see datasets.registration)",
    )
    parser.add_argument(
        "--no-color-baseline",
        action="store_true",
        help="register color as if the RGB and IR cameras shared their optical centre (no 2.5 cm offset)",
    )
    parser.add_argument("--mesh", type=Path, default=None, help="also write the field's mesh to this PLY")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def field_config(overrides: list[str], device: str | None = None) -> Any:
    """The field's settings: the defaults with ``KEY=VALUE`` overrides dotted from the MapperConfig root.

    Args:
        overrides: ``field.<key>=<value>`` strings (``--set``).
        device: Torch device replacing ``field.device`` (None: keep it).

    Returns:
        The :class:`~o2vmap.field.config.FieldConfig` (a ``MapperFieldConfig``: the field's settings plus
        ``enabled``, which the benchmark ignores).

    Raises:
        ValueError: An unknown key, an invalid value, or a key outside ``field.`` (the message names it).
    """
    from o2vmap.io.config_file import build_config

    for item in overrides:
        key = item.split("=", 1)[0].strip()
        if key != "field" and not key.startswith("field."):
            raise ValueError(
                f"--set {key}: bench field maps with the field alone; only field.* settings apply "
                "(e.g. --set field.sampling.n_stratified=12)"
            )
    changes = list(overrides) + ([f"field.device={device}"] if device is not None else [])
    return build_config(None, None, changes).field


def run(args: argparse.Namespace) -> int:
    """Run the benchmark; returns the exit code."""
    from o2vmap.bench.field import FieldBenchOptions, run_field_bench

    cfg = field_config(args.overrides, args.device)
    if args.iters is not None:
        if args.iters < 1:
            raise ValueError(f"--iters: expected >= 1, got {args.iters}")
        cfg.optim.iters_per_frame = args.iters
    if args.rays is not None:
        if args.rays < 1:
            raise ValueError(f"--rays: expected >= 1, got {args.rays}")
        cfg.sampling.num_rays = args.rays
    options = FieldBenchOptions(
        data=args.data,
        frames=args.frames,
        stride=args.stride,
        heldout_first=args.heldout_first,
        heldout=args.heldout,
        eval_scale=args.eval_scale,
        threads=args.threads,
        tsdf=not args.no_tsdf,
        register_color=not args.no_register_color,
        color_baseline=not args.no_color_baseline,
        mesh=args.mesh,
    )
    result = run_field_bench(options, cfg)
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k}: {v}")
    return 0
