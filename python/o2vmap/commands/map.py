"""``o2vmap map DATASET --out RUN_DIR``: map a dataset online into a run folder (resumable).

Saves the run every ``--save-every`` frames and at the end (atomically: a crash or Ctrl-C never leaves an
unreadable run; Ctrl-C saves before exiting). Arguments, the config (every value checked), the dataset (its poses
and first frame) and the models are checked and built before the run folder is created. ``--resume`` loads the run and continues with the next frame of the
same selection; frames already mapped are not repeated.

The run folder's ``log.txt`` gets one line per frame (stage times, fps), the saves, warnings and errors; a
``--resume`` appends to it (see :mod:`o2vmap.io.run_log`). ``--rerun`` streams the frames, the growing map and the
instance boxes to a rerun viewer, ``--rerun-save FILE.rrd`` writes them to a file (see :mod:`o2vmap.viz.rerun_log`;
needs the ``rerun`` extra).

Several datasets (``o2vmap map SCENE_A SCENE_B --out DIR``, or a quoted glob ``'scans/*'``) map into
``DIR/<dataset folder name>/``, one run folder each, one after another or, with ``--ray [ADDRESS]``, as Ray tasks
(see :mod:`o2vmap.commands.scenes`); a finished run is skipped, an unfinished one continues where it was saved (with
the same settings), one failing dataset does not stop the others, and a table at the end says how each went.

``--segmenter NAME`` / ``--embedder NAME`` choose the perception backends as ``o2vmap eval`` does (the same as
``--set perception.segmenter=NAME``; ``gt`` and ``oracle`` need a dataset with ground truth, e.g. an o2v scene
folder with ``gt/``); ``--label-noise P`` / ``--feature-noise S`` give the oracle its per-frame mistakes.
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from o2vmap.commands.arguments import add_noise_options, add_set_option, check_noise_options
from o2vmap.commands.scenes import GLOB_CHARACTERS, add_scene_options
from o2vmap.io.frame_selection import parse_frames

if TYPE_CHECKING:
    from o2vmap.executors.scenes import SceneTask


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``o2vmap map``."""
    parser.add_argument(
        "dataset",
        type=Path,
        nargs="+",
        metavar="DATASET",
        help="dataset folder (o2v, Replica, ScanNet, TUM, 7-Scenes, nerfstudio) or ROS bag (.bag, ROS 2 folder, "
        ".mcap); several, or a quoted glob, map each into --out DIR/<folder name>/",
    )
    parser.add_argument("--format", default=None, help="dataset format (default: detected from the folder)")
    parser.add_argument(
        "--preset", default="cpu", choices=("cpu", "paper", "default"), help="config preset (default cpu)"
    )
    parser.add_argument("--config", type=Path, default=None, help="partial config file (.json, .toml, .yaml)")
    add_set_option(parser)
    add_backend_options(parser)
    parser.add_argument(
        "--frames",
        default=None,
        metavar="A:B:S",
        help="frame selection, Python slice over the dataset's frames (e.g. 0:200:2); one that selects no frame is "
        "refused",
    )
    parser.add_argument(
        "--out",
        required=True,
        type=Path,
        help="run folder to write (created); with several datasets the folder of their run folders",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out from its last save (same dataset/frames; several datasets always continue "
        "unfinished runs and skip finished ones)",
    )
    parser.add_argument(
        "--save-every", type=int, default=50, metavar="N", help="save every N frames (0: only at the end; default 50)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress line")
    parser.add_argument(
        "--rerun", action="store_true", help="stream frames, map and instances to a rerun viewer (o2vmap[rerun])"
    )
    parser.add_argument(
        "--rerun-save", type=Path, default=None, metavar="FILE.rrd", help="write the rerun recording to a file"
    )
    parser.add_argument(
        "--rerun-every", type=int, default=5, metavar="N", help="log the map to rerun every N frames (default 5)"
    )
    add_scene_options(parser)
    bag = parser.add_argument_group("ROS bags (detected when unambiguous; see o2vmap.datasets.rosbag)")
    for option, what in _BAG_OPTIONS:
        bag.add_argument(f"--{option}", default=None, metavar="NAME", help=what)
    bag.add_argument(
        "--sync-tolerance",
        type=float,
        default=None,
        metavar="SECONDS",
        help="largest color-depth stamp difference of a frame (default 0.02)",
    )


def add_backend_options(parser: argparse.ArgumentParser) -> None:
    """Add ``--segmenter``, ``--embedder`` (default: the config's) and the oracle's noise options."""
    from o2vmap.perception.config import EMBEDDER_NAMES, SEGMENTER_NAMES

    parser.add_argument(
        "--segmenter",
        default=None,
        choices=SEGMENTER_NAMES,
        help="segment-everything backend (default: the config's; gt = ground-truth masks from the dataset's gt/)",
    )
    parser.add_argument(
        "--embedder",
        default=None,
        choices=EMBEDDER_NAMES,
        help="language embedder (default: the config's; oracle = SIMULATED features from the dataset's gt/)",
    )
    add_noise_options(parser)


def backend_overrides(args: argparse.Namespace) -> list[str]:
    """``--set`` lines for ``--segmenter``, ``--embedder`` and the noise options (applied after ``--set``)."""
    out = []
    if getattr(args, "segmenter", None) is not None:
        out.append(f"perception.segmenter={args.segmenter}")
    if getattr(args, "embedder", None) is not None:
        out.append(f"perception.embedder={args.embedder}")
    for key in ("label_noise", "feature_noise"):
        if getattr(args, key, None) is not None:
            out.append(f"perception.embedders.oracle.{key}={float(getattr(args, key))!r}")
    return out


_BAG_OPTIONS = (
    ("color-topic", "color image topic (sensor_msgs/Image or CompressedImage)"),
    ("depth-topic", "depth image topic (16UC1, 32FC1 or compressedDepth)"),
    ("camera-info-topic", "the color camera's sensor_msgs/CameraInfo topic"),
    ("depth-camera-info-topic", "the depth camera's CameraInfo (only for depth not registered to color)"),
    ("pose-topic", "PoseStamped / PoseWithCovarianceStamped / TransformStamped / Odometry topic instead of /tf"),
    ("world-frame", "TF frame the poses are expressed in (default: the root of the camera's TF tree)"),
    ("camera-frame", "the color camera's optical TF frame (default: the color images' frame_id)"),
    ("pose-frame", "the frame a PoseStamped --pose-topic describes, linked to the camera by the TF (default: camera)"),
)


def dataset_options(args: argparse.Namespace) -> dict[str, Any]:
    """The reader options given on the command line (ROS bag topics and frames), by ``load()`` keyword."""
    names = [option.replace("-", "_") for option, _ in _BAG_OPTIONS] + ["sync_tolerance"]
    return {name: getattr(args, name) for name in names if getattr(args, name, None) is not None}


class _Progress:
    """A progress line on stderr: tqdm when installed, else a plain line per frame."""

    def __init__(self, total: int, initial: int, quiet: bool) -> None:
        self.quiet = quiet
        self.total = total
        self.count = initial
        self.start = time.perf_counter()
        self.done_here = 0
        self.bar: Any = None
        if not quiet:
            try:
                from tqdm import tqdm

                self.bar = tqdm(total=total, initial=initial, unit="frame", file=sys.stderr, dynamic_ncols=True)
            except ImportError:
                self.bar = None

    def stage(self, name: str) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(f"stage={name}", refresh=True)
        elif not self.quiet:
            print(f"[{self.count}/{self.total}] {name}", file=sys.stderr, flush=True)

    def advance(self, stats: dict[str, Any]) -> None:
        self.count += 1
        self.done_here += 1
        fps = self.done_here / max(time.perf_counter() - self.start, 1e-9)
        secs = stats.get("seconds", {})
        slowest = max((k for k in secs if k not in ("total", "wait")), key=lambda k: secs[k], default="map")
        if self.bar is not None:
            self.bar.set_postfix_str(f"{fps:.2f} frames/s, stage={slowest}", refresh=False)
            self.bar.update(1)
        elif not self.quiet:
            print(f"[{self.count}/{self.total}] {fps:.2f} frames/s, slowest stage {slowest}", file=sys.stderr)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run(args: argparse.Namespace) -> int:
    """Map the dataset into the run folder (or several datasets into their run folders); returns the exit code."""
    values = list(args.dataset) if isinstance(args.dataset, (list, tuple)) else [args.dataset]
    if len(values) == 1 and args.ray is None and not (GLOB_CHARACTERS & set(str(values[0]))):
        args.dataset = Path(values[0])
        return _run_one(args)
    return _run_scenes(args, values)


def _run_scenes(args: argparse.Namespace, values: list[Path]) -> int:
    """Several datasets (or one with ``--ray``): one run folder each, serially or as Ray tasks."""
    from o2vmap.commands.scenes import run_many, scene_arguments, scene_names, several
    from o2vmap.executors.scenes import SceneTask
    from o2vmap.io.config_file import build_config

    scenes = scene_arguments(values, args, "DATASET")
    many = several(values, scenes)
    if args.rerun or args.rerun_save is not None:
        raise ValueError("--rerun / --rerun-save: one dataset at a time, without --ray")
    if args.save_every < 0:
        raise ValueError(f"--save-every: expected >= 0, got {args.save_every}")
    parse_frames(args.frames)
    asked = None
    if not args.resume:  # every setting checked before any run starts
        asked = build_config(None if args.preset == "default" else args.preset, args.config, args.overrides)
    names = scene_names(scenes, "DATASET")
    out: Path = args.out
    if many and out.exists() and not out.is_dir():
        raise ValueError(f"--out: {out} is a file; several datasets need a folder for their run folders")
    tasks = [
        SceneTask(name, scene, str(out / name if many else out)) for name, scene in zip(names, scenes, strict=True)
    ]
    job_args = argparse.Namespace(**{k: v for k, v in vars(args).items() if k != "dataset"})
    return run_many(
        tasks,
        functools.partial(map_scene, job_args),
        args,
        finished=functools.partial(_scene_finished, None if asked is None else asked.to_dict()),
        describe=_scene_row,
        quiet=args.quiet,
    )


def map_scene(args: argparse.Namespace, task: SceneTask) -> None:
    """Map one dataset of a many-dataset run into its run folder (a Ray task or a serial step).

    A finished run is left alone; an unfinished one continues, if it was made with the settings asked for now.

    Raises:
        ValueError: The run folder holds an unfinished run of other settings (the message says which key differs),
            or any error of ``o2vmap map`` itself.
    """
    from o2vmap.io.run_folder import MANIFEST, read_run_info

    one = argparse.Namespace(**vars(args))
    one.dataset, one.out = Path(task.scene), Path(task.out)
    one.quiet, one.rerun, one.rerun_save = True, False, None
    one.resume = False
    if (one.out / MANIFEST).is_file():
        info = read_run_info(one.out)
        if _complete(info):
            return
        one.resume = True
        if not args.resume:  # continued with the saved settings, which must be the ones asked for
            _check_same_settings(_asked(one), one, info)
            one.config, one.overrides = None, []
    _run_one(one)


def _complete(info: Any) -> bool:
    """Whether a run folder's run mapped every frame of its selection."""
    total = info.run.get("total")
    return isinstance(total, int) and int(info.run.get("position", info.frames_added)) >= total


def _scene_finished(asked: dict[str, Any] | None, task: SceneTask) -> bool:
    """Whether a dataset's run folder holds its finished run (skipped then).

    Raises:
        ValueError: It holds a finished run of another dataset or of other settings than ``asked`` (the config
            asked for; None with ``--resume``: the saved settings are taken as they are).
    """
    from o2vmap.io.run_folder import MANIFEST, RunFolderError, read_run_info

    if not (Path(task.out) / MANIFEST).is_file():
        return False
    try:
        info = read_run_info(task.out)
    except RunFolderError:
        return False  # the job reports it
    if not _complete(info):
        return False
    saved = info.run.get("dataset", {}).get("path", "")
    if Path(saved).resolve() != Path(task.scene).resolve():
        raise ValueError(f"--out: {task.out} holds the run of {saved}, not of {task.scene}")
    if asked is not None:
        _check_same_settings(asked, argparse.Namespace(dataset=task.scene, out=task.out), info, finished=True)
    return True


def _scene_row(task: SceneTask) -> dict[str, str]:
    """A many-dataset table row, read from the run folder's manifest."""
    from o2vmap.io.run_folder import read_run_info

    info = read_run_info(task.out)
    summary = info.manifest.get("summary", {})
    row = {
        "frames": f"{info.run.get('position', info.frames_added)}/{info.run.get('total', '?')}",
        "leaves": str(summary.get("leaves", "?")),
        "instances": str(summary.get("instances", "?")),
    }
    fps = summary.get("fps")
    row["fps"] = f"{fps:.2f}" if isinstance(fps, (int, float)) else "-"
    skipped = summary.get("perception", {}).get("skipped", 0) if isinstance(summary.get("perception"), dict) else 0
    if skipped:
        row["perception_skipped"] = str(skipped)
    return row


def _asked(args: argparse.Namespace) -> dict[str, Any]:
    """The config the arguments ask for (the preset, --config, --set), as plain data."""
    from o2vmap.io.config_file import build_config

    return build_config(None if args.preset == "default" else args.preset, args.config, args.overrides).to_dict()


def _check_same_settings(asked: dict[str, Any], args: argparse.Namespace, info: Any, *, finished: bool = False) -> None:
    """A run is continued (or counted as done) only with the settings asked for now.

    Raises:
        ValueError: The saved config differs from ``asked`` (the message names the first key that differs).
    """
    from o2vmap.config import MapperConfig

    saved = MapperConfig.from_dict(info.manifest["config"]).to_dict()
    difference = _first_difference(json.loads(json.dumps(asked)), json.loads(json.dumps(saved)))
    if difference is None:
        return
    what = f"{_value_at(saved, difference)!r} there, {_value_at(asked, difference)!r} asked"
    if finished:
        raise ValueError(
            f"--out: {args.out} holds a finished run made with other settings ({difference}: {what}); remove it "
            "to map the dataset again, or choose another --out"
        )
    raise ValueError(
        f"--out: {args.out} holds an unfinished run made with other settings ({difference}: {what}); continue it "
        f"with `o2vmap map {args.dataset} --out {args.out} --resume`, or remove it"
    )


def _first_difference(a: Any, b: Any, prefix: str = "") -> str | None:
    if isinstance(a, dict) and isinstance(b, dict):
        for key in list(a) + [k for k in b if k not in a]:
            found = _first_difference(a.get(key), b.get(key), f"{prefix}.{key}" if prefix else str(key))
            if found is not None:
                return found
        return None
    return None if a == b else (prefix or "config")


def _value_at(tree: Any, dotted: str) -> Any:
    for key in dotted.split("."):
        tree = tree.get(key) if isinstance(tree, dict) else None
    return tree


def _run_one(args: argparse.Namespace) -> int:
    """Map one dataset into its run folder; returns the exit code."""
    from o2vmap.io.run_folder import MANIFEST, read_run_info

    if args.save_every < 0:
        raise ValueError(f"--save-every: expected >= 0, got {args.save_every}")
    out: Path = args.out
    if not Path(args.dataset).exists():
        raise FileNotFoundError(f"DATASET: folder or bag not found: {args.dataset}")
    options = dataset_options(args)
    if args.resume:
        info = read_run_info(out)
        if args.config is not None or args.overrides or backend_overrides(args):
            raise ValueError(
                "--resume: the run keeps its saved config; drop --config / --set / --segmenter / --embedder / noise"
            )
        saved = info.run.get("dataset", {})
        if Path(saved.get("path", "")).resolve() != Path(args.dataset).resolve():
            raise ValueError(f"--resume: {out} was mapped from {saved.get('path')}, not {args.dataset}")
        if args.frames is not None and args.frames != saved.get("frames"):
            raise ValueError(f"--frames: the run used {saved.get('frames')!r}; resume it with the same selection")
        if options and options != saved.get("options", {}):
            raise ValueError(f"--resume: the run read its dataset with {saved.get('options', {})}; drop the options")
        frames_text, fmt = saved.get("frames"), saved.get("format")
        options = dict(saved.get("options", {}))
    else:
        if (out / MANIFEST).exists():
            raise ValueError(f"--out: {out} already holds a run; pass --resume to continue it or choose another folder")
        frames_text, fmt = args.frames, args.format
    # argument, config and dataset errors come out before anything is written
    selection = parse_frames(frames_text)
    config = None
    if not args.resume:
        from o2vmap.io.config_file import build_config

        check_noise_options(args, None)
        overrides = [*args.overrides, *backend_overrides(args)]
        config = build_config(None if args.preset == "default" else args.preset, args.config, overrides)
        check_noise_options(args, config.perception.embedder)
    rerun = _open_rerun(args)
    try:
        first = int(info.run.get("position", info.frames_added)) if args.resume else 0
        args.dataset_options = options
        dataset, frames = _open_frames(args, selection, frames_text, fmt, first)
        mapper = None
        if not args.resume:  # the models are built before the run folder is created: a failure leaves nothing
            from o2vmap.mapper import Mapper

            _check_ground_truth(config, dataset, args.dataset)
            mapper = Mapper(config, classes=_classes(dataset))
        from o2vmap.io.run_log import run_log

        with run_log(out) as log:
            for note in getattr(dataset, "notes", None) or []:  # said by the reader before the log was open
                log.info("dataset: %s", note)
            if dataset.skipped:
                log.warning(
                    "%s: the reader skipped %d frame(s) (%s); --frames counts the %d it kept",
                    *(args.dataset, len(dataset.skipped), dataset.skipped[0].reason, len(dataset)),
                )
            return _map(args, out, (dataset, frames, frames_text), mapper, log, rerun)
    finally:
        if rerun is not None:
            rerun.close()


def _open_frames(
    args: argparse.Namespace, selection: slice, frames_text: str | None, fmt: str | None, first: int
) -> tuple[Any, Any]:
    """The dataset and its selected frames; refuses an empty selection and reads the first frame to map.

    Raises:
        ValueError: The selection holds no frame (naming ``--frames``), or the dataset cannot be read (its reader's
            ``DatasetError`` names the file).
    """
    from o2vmap.datasets import load

    dataset = load(args.dataset, format=fmt, **getattr(args, "dataset_options", {}))
    frames = dataset[selection]
    if len(frames) == 0:
        raise ValueError(
            f"--frames: {frames_text!r} selects no frame of the {len(dataset)} frames of {args.dataset}"
            f" (positions 0..{len(dataset) - 1})"
        )
    if 0 <= first < len(frames):
        frames[first]  # read the first frame to map, so an unreadable dataset (e.g. 8-bit depth) fails here
    return dataset, frames


def _check_ground_truth(config: Any, dataset: Any, path: Path) -> None:
    """Refuse the ``gt`` segmenter / ``oracle`` embedder on a dataset without ground-truth instances.

    Raises:
        ValueError: Naming the option and the dataset.
    """
    perception = config.perception
    needs = [f"--segmenter {perception.segmenter}"] if perception.segmenter == "gt" else []
    needs += [f"--embedder {perception.embedder}"] if perception.embedder == "oracle" else []
    if needs and not _classes(dataset):
        raise ValueError(
            f"{' / '.join(needs)}: needs ground-truth instances and classes (gt/instances/ and gt/objects.json of an "
            f"o2v scene folder), and {path} has none"
        )


def _classes(dataset: Any) -> dict[int, str]:
    """Class name per ground-truth instance id of the dataset (empty without ground truth)."""
    gt = getattr(dataset, "ground_truth", None)
    return {int(i): str(o.get("class", "")) for i, o in gt.objects.items()} if gt else {}


def _open_rerun(args: argparse.Namespace) -> Any:
    """The rerun logger asked for by ``--rerun`` / ``--rerun-save``, or None."""
    if not args.rerun and args.rerun_save is None:
        return None
    from o2vmap.viz.rerun_log import RerunLogger

    return RerunLogger(spawn=args.rerun, save=args.rerun_save, map_every=args.rerun_every, recording_name=str(args.out))


def _map(
    args: argparse.Namespace,
    out: Path,
    frames: tuple[Any, Any, str | None],
    mapper: Any,
    log: logging.Logger,
    rerun: Any,
) -> int:
    """Map the remaining frames (loading the mapper with ``--resume``), save; logs to ``log`` and ``rerun``.

    Args:
        args: The command's arguments.
        out: The run folder.
        frames: ``(dataset, the selected frames, the selection's text)``.
        mapper: The new run's mapper (None with ``--resume``: loaded from the run folder).
        log: The run's logger.
        rerun: A :class:`o2vmap.viz.rerun_log.RerunLogger` or None.
    """
    from o2vmap.io.run_folder import load_mapper, save_mapper
    from o2vmap.io.run_log import frame_line

    dataset, frames, frames_text = frames
    classes = _classes(dataset)
    options = getattr(args, "dataset_options", {})
    intr = dataset.intrinsics
    run_info = {
        "dataset": {
            "path": str(Path(args.dataset).resolve()),
            "format": dataset.format,
            "frames": frames_text,
            **({"options": options} if options else {}),
        },
        "classes": {str(k): v for k, v in classes.items()},
        "intrinsics": {
            "width": intr.width,
            "height": intr.height,
            "fx": intr.fx,
            "fy": intr.fy,
            "cx": intr.cx,
            "cy": intr.cy,
        },
        "position": 0,
        "total": len(frames),
    }
    if args.resume:
        mapper, info = load_mapper(out, classes=classes)
        position = int(info.run.get("position", info.frames_added))
        log.info(
            "resume %s at %d/%d frames (%s, frames %s)", out, position, len(frames), args.dataset, frames_text or "all"
        )
    else:
        position = 0
        log.info(
            "start %s: %d frames of %s (%s, frames %s), preset %s",
            *(out, len(frames), args.dataset, dataset.format, frames_text or "all", args.preset),
        )
        choice = getattr(mapper.embedder, "auto_choice", None)
        if choice:  # said while the models were built, before the log was open
            log.info("embedder auto chose %s", choice)
    if rerun is not None:
        rerun.set_up(frames.poses)  # the selection's poses (no image is read), not the first camera alone
    progress = _Progress(len(frames), position, args.quiet)
    pending: list[dict[str, Any]] = []
    session_start, session_frames = time.perf_counter(), 0

    def save(stage: str) -> None:
        progress.stage(stage)
        run_info["position"] = position
        saved = save_mapper(mapper, out, run=run_info, new_stats=pending)
        pending.clear()
        log.info("saved generation %d at %d/%d frames", saved.generation, position, len(frames))

    try:
        progress.stage("load")
        for i in range(position, len(frames)):
            try:
                frame = frames[i]
                stats = mapper.add_frame(frame)
            except (ValueError, TypeError, OSError):
                # a frame that cannot be read or mapped (a truncated image, depth of the wrong size, ...): save
                # what was mapped before it, then let the caller report the frame's error (--resume retries it)
                progress.close()
                if pending:
                    try:
                        save("save (error)")
                    except Exception as error:  # report the frame's error; the failed save goes to the log
                        log.error("could not save the frames before the error: %s", error)
                raise
            position = i + 1
            session_frames += 1
            pending.append(stats)
            progress.advance(stats)
            fps = session_frames / max(time.perf_counter() - session_start, 1e-9)
            log.info(frame_line(position, len(frames), stats, fps))
            if rerun is not None:
                rerun.log_frame(i, frame, mapper, stats)
            if args.save_every and position % args.save_every == 0 and position < len(frames):
                save("save")
        save("save")
        _log_last_map(rerun, position, mapper)
    except KeyboardInterrupt:
        save("save (interrupted)")
        _log_last_map(rerun, position, mapper)
        progress.close()
        log.warning("interrupted at %d/%d frames; saved (--resume continues)", position, len(frames))
        print(f"o2vmap map: interrupted; saved {position}/{len(frames)} frames to {out} (--resume continues)")
        return 130
    finally:
        mapper.close()
    progress.close()
    s = mapper.summary()
    summary = (
        f"mapped {position}/{len(frames)} frames into {out}: {s['leaves']} leaves, {s['instances']} instances, "
        f"{s['fps']:.2f} frames/s"
    )
    log.info("done: %s", summary)
    counters = s.get("perception", {})
    if counters.get("retries") or counters.get("skipped"):
        log.warning(
            "perception: %d frames sent again after their Ray actor died (%d actors replaced); %d skipped after "
            "too many deaths (frames %s)",
            *(counters["retries"], counters["restarts"], counters["skipped"], counters["skipped_frames"]),
        )
    print(summary)
    return 0


def _log_last_map(rerun: Any, position: int, mapper: Any) -> None:
    """Log the map as it is after the last mapped frame to rerun (when asked for and a frame was mapped)."""
    if rerun is not None and position > 0:
        rerun.log_map(position - 1, mapper)
