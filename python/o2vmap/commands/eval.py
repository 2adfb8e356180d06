"""``o2vmap eval SCENE_DIR``: the arguments of :func:`o2vmap.eval.runner.run_eval`.

``o2vmap eval SCENE_DIR --embedder E --segmenter S --methods full,2d,no-voting,no-split --frames A:B:S --out R.json``;
``--label-noise P --feature-noise S`` give the oracle per-frame mistakes; ``--config FILE`` and ``--set KEY=VALUE``
(dotted from the MapperConfig root, as for ``o2vmap map``) set everything else.

Several scenes (``o2vmap eval SCENE_A SCENE_B --out DIR``, or a quoted glob) write ``DIR/<scene folder name>.json``
each, one after another or, with ``--ray [ADDRESS]``, as Ray tasks (:mod:`o2vmap.commands.scenes`); a scene whose
report exists is not evaluated again, a failing scene does not stop the others, and a table at the end gives each
scene's mean IoU per method. Each report is the one a single-scene run of that scene writes.
"""

from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from o2vmap.commands.arguments import add_noise_options, add_set_option, check_noise_options
from o2vmap.commands.scenes import GLOB_CHARACTERS, add_scene_options
from o2vmap.eval.baseline2d import DEFAULT_RULE, DEFAULT_THRESHOLD, RULES
from o2vmap.eval.runner import METHODS, EvalConfig

if TYPE_CHECKING:
    from o2vmap.executors.scenes import SceneTask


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
        "scene_dir",
        metavar="SCENE_DIR",
        nargs="+",
        help="o2v scene folder with gt/ (e.g. from `o2vmap sim make`); several, or a quoted glob, write --out "
        "DIR/<folder name>.json each",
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
    parser.add_argument(
        "--out", default=None, help="write the JSON report here (with several scenes: the folder of their reports)"
    )
    add_scene_options(parser)


def _semantic_every(args: argparse.Namespace) -> int | None:
    """``--semantic-every``, else None where ``--set semantic_every=N`` gives it, else ``--eval-every``."""
    if args.semantic_every is not None:
        return args.semantic_every
    if any(item.split("=", 1)[0].strip() == "semantic_every" for item in args.overrides):
        return None  # the --set value stands
    return args.eval_every


def run(args: argparse.Namespace) -> int:
    """Run the evaluation, print the table and write the report (or, for several scenes, their reports).

    Args:
        args: Parsed arguments.

    Returns:
        0 on success.
    """
    from o2vmap.eval.report import format_table, write_report
    from o2vmap.eval.runner import run_eval

    values = list(args.scene_dir) if isinstance(args.scene_dir, (list, tuple)) else [args.scene_dir]
    config = _eval_config(args)
    if len(values) > 1 or args.ray is not None or GLOB_CHARACTERS & set(str(values[0])):
        return _run_scenes(args, values, config)
    report = run_eval(values[0], config, progress=lambda line: print(line, file=sys.stderr))
    print(format_table(report))
    if args.out:
        print(f"wrote {write_report(report, args.out)}")
    return 0


def _run_scenes(args: argparse.Namespace, values: list[str], config: EvalConfig) -> int:
    """Several scenes (or one with ``--ray``): one report each, serially or as Ray tasks."""
    from o2vmap.commands.scenes import run_many, scene_arguments, scene_names, several
    from o2vmap.eval.scene_job import eval_task
    from o2vmap.executors.scenes import SceneTask

    scenes = scene_arguments(values, args, "SCENE_DIR")
    many = several(values, scenes)
    if not args.out:
        raise ValueError("--out: several scenes (or --ray) write their reports as files; give the folder (or file)")
    out = Path(args.out)
    if many and out.exists() and not out.is_dir():
        raise ValueError(f"--out: {out} is a file; several scenes need a folder for their reports")
    if not many and out.is_dir():
        raise ValueError(f"--out: {out} is a folder; one scene writes one report file")
    names = scene_names(scenes, "SCENE_DIR")
    tasks = [
        SceneTask(name, scene, str(out / f"{name}.json" if many else out))
        for name, scene in zip(names, scenes, strict=True)
    ]
    return run_many(
        tasks,
        functools.partial(eval_task, config),
        args,
        finished=functools.partial(_report_finished, config),
        describe=_report_row,
    )


def _report_finished(config: EvalConfig, task: SceneTask) -> bool:
    """Whether the scene's report exists (skipped then).

    Raises:
        ValueError: It is the report of other settings (the message names the first that differs).
    """
    from o2vmap.eval.scene_job import read_report, settings_difference

    report = read_report(task.out)
    if report is None:
        return False
    difference = settings_difference(report, config)
    if difference is not None:
        raise ValueError(
            f"--out: {task.out} is a report made with other settings ({difference}); remove it to evaluate the "
            "scene again, or choose another --out"
        )
    return True


def _report_row(task: SceneTask) -> dict[str, str]:
    """A many-scene table row, read from the scene's report: mean IoU per method."""
    from o2vmap.eval.scene_job import read_report

    report = read_report(task.out)
    if report is None:
        raise ValueError("not a report")
    row = {"frames": str(report.get("mapped_frames", "?"))}
    for method, entry in report["methods"].items():
        value = entry.get("mean_iou") if isinstance(entry, dict) else None
        row[f"mIoU {method}"] = "-" if not isinstance(value, (int, float)) else f"{value:.3f}"
    return row


def _eval_config(args: argparse.Namespace) -> EvalConfig:
    """The :class:`~o2vmap.eval.runner.EvalConfig` of the arguments (checked)."""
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
    return config
