"""``o2vmap eval SCENE_DIR``: the arguments of :func:`o2vmap.eval.runner.run_eval`.

``o2vmap eval SCENE_DIR --embedder E --segmenter S --methods full,2d,no-voting,no-split --frames A:B:S --out R.json``;
``--label-noise P --feature-noise S`` give the oracle per-frame mistakes; ``--config FILE`` and ``--set KEY=VALUE``
(dotted from the MapperConfig root, as for ``o2vmap map``) set everything else.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from o2vmap.commands.arguments import add_noise_options, add_set_option, check_noise_options
from o2vmap.eval.baseline2d import DEFAULT_RULE, DEFAULT_THRESHOLD, RULES
from o2vmap.eval.runner import METHODS


def _methods(text: str) -> tuple[str, ...]:
    names = tuple(m.strip() for m in text.split(",") if m.strip())
    unknown = [m for m in names if m not in METHODS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"--methods: unknown {unknown or text!r}; choose from {', '.join(METHODS)}")
    return names


def _frames(text: str) -> slice:
    from o2vmap.eval.runner import parse_frames

    try:
        return parse_frames(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--frames: {exc}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``eval`` arguments.

    Args:
        parser: The subcommand's parser.
    """
    from o2vmap.perception.registry import EMBEDDERS, SEGMENTERS

    parser.add_argument(
        "scene_dir", metavar="SCENE_DIR", help="o2v scene folder with gt/ (e.g. from `o2vmap sim make`)"
    )
    parser.add_argument(
        "--embedder", default="oracle", choices=EMBEDDERS, help="language embedder (oracle = SIMULATED)"
    )
    parser.add_argument("--segmenter", default="gt", choices=SEGMENTERS, help="segment-everything backend")
    parser.add_argument(
        "--methods", type=_methods, default=METHODS, help=f"comma-separated methods (default {','.join(METHODS)})"
    )
    parser.add_argument("--frames", type=_frames, default=slice(None), help="frames to map, A:B:S (default all)")
    parser.add_argument("--eval-every", type=int, default=1, help="evaluate every n-th mapped frame (default 1)")
    parser.add_argument("--preset", default="cpu", choices=("cpu", "paper"), help="MapperConfig preset")
    parser.add_argument("--config", type=Path, default=None, help="partial config file (.json, .toml, .yaml)")
    add_set_option(parser, "applied to the 3D methods' maps and to the chosen perception backends")
    add_noise_options(parser)
    parser.add_argument(
        "--semantic-every",
        type=int,
        default=None,
        help="the 3D methods run perception every n-th frame (default: --eval-every, so the maps perceive the frames "
        "the 2d baseline is scored on)",
    )
    parser.add_argument("--field", action="store_true", help="train the neural field too (slower)")
    parser.add_argument(
        "--rule",
        default=DEFAULT_RULE,
        choices=(*RULES, "segment"),
        help="pixel decision rule for every method (default classes: argmax over the queries and the scene's other "
        "ground-truth classes, none where another class wins or nothing beats the canonical negatives; argmax: over "
        "the queries alone); segment: the mapper's own Mapper.segment for the 3D methods and threshold for 2d",
    )
    parser.add_argument("--threshold", type=float, default=DEFAULT_THRESHOLD, help="relevance threshold (0.5)")
    parser.add_argument("--no-3d", action="store_true", help="skip the voxel metrics")
    parser.add_argument("--points-per-side", type=int, default=None, help="MobileSAM point grid side")
    parser.add_argument("--out", default=None, help="write the JSON report here")


def _semantic_every(args: argparse.Namespace) -> int | None:
    """``--semantic-every``, else None where ``--set semantic_every=N`` gives it, else ``--eval-every``."""
    if args.semantic_every is not None:
        return args.semantic_every
    if any(item.split("=", 1)[0].strip() == "semantic_every" for item in args.overrides):
        return None  # the --set value stands
    return args.eval_every


def run(args: argparse.Namespace) -> int:
    """Run the evaluation, print the table and write the report.

    Args:
        args: Parsed arguments.

    Returns:
        0 on success.
    """
    from o2vmap.eval.report import format_table, write_report
    from o2vmap.eval.runner import EvalConfig, run_eval

    check_noise_options(args, args.embedder)
    segmenter_config = {}
    if args.points_per_side is not None:
        if args.segmenter not in ("mobilesam", "sam"):
            raise ValueError("--points-per-side applies to the mobilesam and sam segmenters only")
        segmenter_config["points_per_side"] = args.points_per_side
    config = EvalConfig(
        embedder=args.embedder,
        segmenter=args.segmenter,
        methods=args.methods,
        frames=args.frames,
        eval_every=args.eval_every,
        preset=args.preset,
        semantic_every=_semantic_every(args),
        field_enabled=args.field,
        rule=args.rule,
        threshold=args.threshold,
        with_3d=not args.no_3d,
        segmenter_config=segmenter_config,
        config_file=None if args.config is None else str(args.config),
        overrides=tuple(args.overrides),
        label_noise=args.label_noise,
        feature_noise=args.feature_noise,
    )
    report = run_eval(args.scene_dir, config, progress=lambda line: print(line, file=sys.stderr))
    print(format_table(report))
    if args.out:
        print(f"wrote {write_report(report, args.out)}")
    return 0
