"""``o2vmap map DATASET --out RUN_DIR``: map a dataset online into a run folder (resumable).

Saves the run every ``--save-every`` frames and at the end (atomically: a crash or Ctrl-C never leaves an
unreadable run; Ctrl-C saves before exiting). ``--resume`` loads the run and continues with the next frame of the
same selection; frames already mapped are not repeated.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from o2vmap.commands.common import parse_frames


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``o2vmap map``."""
    parser.add_argument("dataset", type=Path, help="dataset folder (o2v, Replica, ScanNet, TUM, 7-Scenes)")
    parser.add_argument("--format", default=None, help="dataset format (default: detected from the folder)")
    parser.add_argument(
        "--preset", default="cpu", choices=("cpu", "paper", "default"), help="config preset (default cpu)"
    )
    parser.add_argument("--config", type=Path, default=None, help="partial config file (.json, .toml, .yaml)")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one setting, dotted (e.g. --set field.optim.iters_per_frame=2); repeatable; values are "
        "JSON when they parse (numbers, true/false, {} ...), else text",
    )
    parser.add_argument("--frames", default=None, metavar="A:B:S", help="frame selection, Python slice (e.g. 0:200:2)")
    parser.add_argument("--out", required=True, type=Path, help="run folder to write (created)")
    parser.add_argument(
        "--resume", action="store_true", help="continue the run in --out from its last save (same dataset/frames)"
    )
    parser.add_argument(
        "--save-every", type=int, default=50, metavar="N", help="save every N frames (0: only at the end; default 50)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress line")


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
    from o2vmap.datasets import load
    from o2vmap.io.config_file import build_config
    from o2vmap.io.run_folder import MANIFEST, load_mapper, read_run_info, save_mapper
    from o2vmap.mapper import Mapper

    if args.save_every < 0:
        raise ValueError(f"--save-every: expected >= 0, got {args.save_every}")
    out: Path = args.out
    if not Path(args.dataset).is_dir():
        raise FileNotFoundError(f"DATASET: folder not found: {args.dataset}")
    if args.resume:
        info = read_run_info(out)
        if args.config is not None or args.overrides:
            raise ValueError("--resume: the run keeps its saved config; drop --config / --set")
        saved = info.run.get("dataset", {})
        if Path(saved.get("path", "")).resolve() != Path(args.dataset).resolve():
            raise ValueError(f"--resume: {out} was mapped from {saved.get('path')}, not {args.dataset}")
        if args.frames is not None and args.frames != saved.get("frames"):
            raise ValueError(f"--frames: the run used {saved.get('frames')!r}; resume it with the same selection")
        frames_text = saved.get("frames")
        fmt = saved.get("format")
    else:
        if (out / MANIFEST).exists():
            raise ValueError(f"--out: {out} already holds a run; pass --resume to continue it or choose another folder")
        frames_text = args.frames
        fmt = args.format
    selection = parse_frames(frames_text)
    dataset = load(args.dataset, format=fmt)
    frames = dataset[selection]
    classes = (
        {int(i): str(o.get("class", "")) for i, o in dataset.ground_truth.objects.items()}
        if getattr(dataset, "ground_truth", None)
        else {}
    )
    intr = dataset.intrinsics
    run_info = {
        "dataset": {"path": str(Path(args.dataset).resolve()), "format": dataset.format, "frames": frames_text},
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
    else:
        config = build_config(None if args.preset == "default" else args.preset, args.config, args.overrides)
        mapper = Mapper(config, classes=classes)
        position = 0
    progress = _Progress(len(frames), position, args.quiet)
    pending: list[dict[str, Any]] = []

    def save(stage: str) -> None:
        progress.stage(stage)
        run_info["position"] = position
        save_mapper(mapper, out, run=run_info, new_stats=pending)
        pending.clear()

    try:
        progress.stage("load")
        for i in range(position, len(frames)):
            stats = mapper.add_frame(frames[i])
            position = i + 1
            pending.append(stats)
            progress.advance(stats)
            if args.save_every and position % args.save_every == 0 and position < len(frames):
                save("save")
        save("save")
    except KeyboardInterrupt:
        save("save (interrupted)")
        progress.close()
        print(f"o2vmap map: interrupted; saved {position}/{len(frames)} frames to {out} (--resume continues)")
        return 130
    finally:
        mapper.close()
    progress.close()
    s = mapper.summary()
    print(
        f"mapped {position}/{len(frames)} frames into {out}: {s['leaves']} leaves, {s['instances']} instances, "
        f"{s['fps']:.2f} frames/s"
    )
    return 0
