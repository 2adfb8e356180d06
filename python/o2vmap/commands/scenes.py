"""Several scenes for ``o2vmap map`` / ``o2vmap eval``: the scene arguments, ``--ray``, the bar and the table.

The scene arguments are folders (or bags) or glob patterns (``'scans/*'``, quoted so the shell leaves it).
With more than one scene, or a pattern, ``--out DIR`` is a folder holding one output per scene, named by the
scene folder's name (``DIR/<name>/`` for ``map``, ``DIR/<name>.json`` for ``eval``); finished outputs are skipped,
an unfinished ``map`` run continues. ``--ray [ADDRESS]`` runs each scene as a Ray task (a local cluster when no
address is given; see :mod:`o2vmap.executors.scenes` for the shared-storage assumption). One progress bar counts
the scenes; a table at the end gives each scene's status, time and result, read back from its files.
"""

from __future__ import annotations

import argparse
import glob
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

GLOB_CHARACTERS = frozenset("*?[")


def add_scene_options(parser: argparse.ArgumentParser) -> None:
    """Add ``--ray [ADDRESS]``, ``--ray-cpus`` and ``--ray-gpus``."""
    group = parser.add_argument_group("several scenes on Ray (see o2vmap.executors.scenes: shared storage)")
    group.add_argument(
        "--ray",
        nargs="?",
        const="",
        default=None,
        metavar="ADDRESS",
        help="run each scene as a Ray task: on the cluster at ADDRESS (host:port, ray://host:port, auto) or, without "
        "one, on a local cluster (started, or the one `ray start` runs on this machine); put it after the scenes "
        "or write --ray=ADDRESS",
    )
    group.add_argument("--ray-cpus", type=float, default=1.0, metavar="N", help="CPUs per scene task (default 1)")
    group.add_argument("--ray-gpus", type=float, default=0.0, metavar="N", help="GPUs per scene task (default 0)")


def scene_arguments(values: Sequence[str | os.PathLike[str]], args: argparse.Namespace, what: str) -> list[str]:
    """The scenes the arguments name, in order: existing paths as given, patterns expanded (sorted).

    An ``--ray`` value that is an existing path was a scene (``--ray SCENE ...``): it moves back to the scenes and
    ``--ray`` means a local cluster.

    Args:
        values: The positional arguments.
        args: The parsed arguments (``args.ray`` may be corrected).
        what: The positional's name for messages (``DATASET``, ``SCENE_DIR``).

    Returns:
        The scene paths (duplicates dropped).

    Raises:
        ValueError: A path that does not exist, a pattern that matches nothing (naming it), or no scene.
    """
    items = [str(v) for v in values]
    ray_value = getattr(args, "ray", None)
    if ray_value and os.path.exists(ray_value):
        items.insert(0, ray_value)
        args.ray = ""
    scenes: list[str] = []
    for item in items:
        if os.path.exists(item):
            found = [item]
        elif GLOB_CHARACTERS & set(item):
            found = sorted(glob.glob(item))
            if not found:
                raise ValueError(f"{what}: the pattern {item!r} matches nothing")
        else:
            raise ValueError(f"{what}: folder or file not found: {item}")
        scenes += [f for f in found if f not in scenes]
    if not scenes:
        raise ValueError(f"{what}: no scene given")
    return scenes


def several(values: Sequence[str | os.PathLike[str]], scenes: Sequence[str]) -> bool:
    """Whether the run is a many-scene one: more than one scene, or a pattern (whatever it matched)."""
    return len(scenes) > 1 or any(bool(GLOB_CHARACTERS & set(str(v))) and not os.path.exists(v) for v in values)


def scene_names(scenes: Sequence[str], what: str) -> list[str]:
    """The output name of each scene (its folder's name).

    Raises:
        ValueError: Two scenes share a name (their outputs would collide; the message names both).
    """
    names: dict[str, str] = {}
    for scene in scenes:
        name = Path(os.path.normpath(scene)).name
        if not name or name in (".", ".."):
            name = Path(os.path.abspath(scene)).name
        if name in names:
            raise ValueError(
                f"{what}: {names[name]} and {scene} have the same folder name {name!r}; their outputs would collide"
            )
        names[name] = scene
    return list(names)


def ray_address(args: argparse.Namespace) -> str | None:
    """``--ray``'s address (None: a local cluster, or the ``ray start`` one on this machine)."""
    return args.ray or None


def check_ray_resources(args: argparse.Namespace) -> None:
    """``--ray-cpus`` / ``--ray-gpus`` are finite numbers >= 0 (ValueError naming the option)."""
    for option, value in (("--ray-cpus", args.ray_cpus), ("--ray-gpus", args.ray_gpus)):
        if not (value >= 0 and value != float("inf")):
            raise ValueError(f"{option}: expected a number >= 0, got {value}")


def run_many(
    tasks: Sequence[Any],
    job: Callable[[Any], Any],
    args: argparse.Namespace,
    *,
    finished: Callable[[Any], bool],
    describe: Callable[[Any], dict[str, str]],
    quiet: bool = False,
) -> int:
    """Run the scene jobs (serially, or as Ray tasks with ``--ray``), with a progress bar and a summary table.

    Args:
        tasks: :class:`~o2vmap.executors.scenes.SceneTask` per scene.
        job: Writes one scene's output (see :func:`o2vmap.executors.scenes.run_scenes`).
        args: The command's arguments (``ray``, ``ray_cpus``, ``ray_gpus``).
        finished: Whether a scene's output is complete (skipped then).
        describe: The result columns of a scene, read from its output files (``{"frames": "60/60", ...}``).
        quiet: No progress bar.

    Returns:
        0 when no scene failed.

    Raises:
        RuntimeError: Some scenes failed (after all ran and the table is printed; the message names them).
    """
    from o2vmap.executors.scenes import run_scenes

    check_ray_resources(args)
    bar = _bar(len(tasks), quiet)

    def advance(outcome: Any) -> None:
        if bar is not None:
            bar.set_postfix_str(f"{outcome.task.name}: {outcome.status}", refresh=False)
            bar.update(1)

    try:
        outcomes = run_scenes(
            tasks,
            job,
            finished=finished,
            use_ray=args.ray is not None,
            ray_address=ray_address(args),
            num_cpus=args.ray_cpus,
            num_gpus=args.ray_gpus,
            on_outcome=advance,
        )
    finally:
        if bar is not None:
            bar.close()
    order = {task.name: i for i, task in enumerate(tasks)}
    outcomes.sort(key=lambda o: order[o.task.name])
    print(format_table(outcomes, describe))
    failed = [o for o in outcomes if o.status == "failed"]
    if failed:
        if os.environ.get("O2VMAP_TRACEBACK"):
            for outcome in failed:
                print(f"--- {outcome.task.name}\n{outcome.detail}", file=sys.stderr)
        names = ", ".join(f"{o.task.name} ({o.error})" for o in failed)
        raise RuntimeError(f"{len(failed)} of {len(outcomes)} scenes failed: {names}")
    return 0


def format_table(outcomes: Sequence[Any], describe: Callable[[Any], dict[str, str]]) -> str:
    """One row per scene: name, status, seconds, the result columns and the output path (or the error)."""
    rows: list[dict[str, str]] = []
    for outcome in outcomes:
        row = {"scene": outcome.task.name, "status": outcome.status}
        row["sec"] = "-" if outcome.seconds != outcome.seconds else f"{outcome.seconds:.1f}"
        if outcome.status != "failed":
            try:
                row.update(describe(outcome.task))
            except Exception as exc:  # the output is unreadable: say so in its row
                row["output"] = f"unreadable: {exc}"
        row.setdefault("output", outcome.task.out if outcome.status != "failed" else f"error: {outcome.error}")
        rows.append(row)
    columns = ["scene", "status", "sec"]
    for row in rows:
        columns += [k for k in row if k not in columns and k != "output"]
    columns.append("output")
    table = [columns] + [[row.get(c, "") for c in columns] for row in rows]
    widths = [max(len(r[i]) for r in table) for i in range(len(columns) - 1)]
    lines = []
    for k, line in enumerate(table):
        cells = [cell.ljust(w) for cell, w in zip(line[:-1], widths, strict=True)] + [line[-1]]
        lines.append("  ".join(cells).rstrip())
        if k == 0:
            lines.append("  ".join("-" * w for w in widths) + "  " + "-" * len(line[-1]))
    done = sum(o.status == "done" for o in outcomes)
    skipped = sum(o.status == "skipped" for o in outcomes)
    failed = sum(o.status == "failed" for o in outcomes)
    lines.append(f"{len(outcomes)} scenes: {done} done, {skipped} skipped (finished before), {failed} failed")
    return "\n".join(lines)


def _bar(total: int, quiet: bool) -> Any:
    if quiet:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, unit="scene", file=sys.stderr, dynamic_ncols=True)
