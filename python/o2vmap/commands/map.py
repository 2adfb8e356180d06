"""``o2vmap map DATASET --out RUN_DIR``: map a dataset online into a run folder (resumable).

Saves the run every ``--save-every`` frames and at the end (atomically: a crash or Ctrl-C never leaves an
unreadable run; Ctrl-C saves before exiting). Arguments, the config (every value checked), the dataset (its poses
and first frame) and the models are checked and built before the run folder is created. ``--resume`` loads the run and continues with the next frame of the
same selection; frames already mapped are not repeated.

The run folder's ``log.txt`` gets one line per frame (stage times, fps), the saves, warnings and errors; a
``--resume`` appends to it (see :mod:`o2vmap.io.run_log`). ``--rerun`` streams the frames, the growing map and the
instance boxes to a rerun viewer, ``--rerun-save FILE.rrd`` writes them to a file (see :mod:`o2vmap.viz.rerun_log`;
needs the ``rerun`` extra).

``--segmenter NAME`` / ``--embedder NAME`` choose the perception backends as ``o2vmap eval`` does (the same as
``--set perception.segmenter=NAME``; ``gt`` and ``oracle`` need a dataset with ground truth, e.g. an o2v scene
folder with ``gt/``); ``--label-noise P`` / ``--feature-noise S`` give the oracle its per-frame mistakes.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path
from typing import Any

from o2vmap.commands.arguments import add_noise_options, add_set_option, check_noise_options
from o2vmap.io.frame_selection import parse_frames


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``o2vmap map``."""
    parser.add_argument(
        "dataset",
        type=Path,
        help="dataset folder (o2v, Replica, ScanNet, TUM, 7-Scenes, nerfstudio) or ROS bag (.bag, ROS 2 folder, .mcap)",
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
    parser.add_argument("--out", required=True, type=Path, help="run folder to write (created)")
    parser.add_argument(
        "--resume", action="store_true", help="continue the run in --out from its last save (same dataset/frames)"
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
    """Map the dataset into the run folder; returns the exit code."""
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
    print(summary)
    return 0


def _log_last_map(rerun: Any, position: int, mapper: Any) -> None:
    """Log the map as it is after the last mapped frame to rerun (when asked for and a frame was mapped)."""
    if rerun is not None and position > 0:
        rerun.log_map(position - 1, mapper)
