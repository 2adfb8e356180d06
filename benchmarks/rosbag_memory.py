"""Peak memory of reading and mapping a long synthetic ROS bag: the bag reader streams, so memory stays bounded.

    PYTHONPATH=python:tests python3 benchmarks/rosbag_memory.py --frames 1200 --size 320x240 [--storage ros1]

Memory figures are each process's own peak (``VmHWM``), every measurement in a fresh process.

1. Renders a loop of the ``tabletop`` sim (``--loop`` frames) and writes a bag of ``--frames`` frames cycling it (raw
   ``rgb8`` + ``16UC1`` images, a RealSense driver's names and TF; ``tests/rosbag_fixtures.py`` writes it with
   rosbags' own writer), so the bag is large while rendering stays cheap.
2. In a fresh process: opens the bag with ``o2vmap.datasets.load`` and decodes every frame in order; reports the
   resident memory after the imports, after indexing and at the peak (``ru_maxrss``).
3. In fresh processes: ``o2vmap map BAG --frames 0:N`` for N = a quarter of the frames and all of them, with a light
   config (Felzenszwalb + ConSE every 30 frames, a small field with at most 20 keyframes); the peak resident memory of
   each. Frames of the loop repeat, so the map stops growing after the first loop: a reader that held the bag in
   memory would add about the bag's size to the long run's peak, a streaming one adds nothing.

Prints one JSON line (sizes in MB). Timings are not the point (and vary with the machine's load).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAP_SETTINGS = [
    "perception.segmenter=felzenszwalb",
    "perception.embedder=conse",
    "semantic_every=30",
    "field.sampling.num_rays=256",
    "field.color_grid.levels=0",
    "field.optim.first_frame_iters=5",
    "field.optim.iters_per_frame=1",
    "field.optim.max_keyframes=20",
]


def _rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _peak_mb() -> float:
    """This process's peak resident memory (``VmHWM``: per address space, so not inherited through fork/exec as
    ``ru_maxrss`` is, which would report the bag-writing parent's peak)."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def write(bag: Path, frames: int, loop: int, size: tuple[int, int], storage: str) -> dict:
    """Render the loop and write the bag; returns its size."""
    sys.path.insert(0, str(ROOT / "tests"))
    from o2vmap.datasets.sim import Simulator
    from rosbag_fixtures import BagSpec, write_bag

    with Simulator("tabletop", 0, size[0], size[1]) as sim:
        rendered = list(sim.frames(loop))
    sequence = [rendered[i % loop] for i in range(frames)]
    start = time.perf_counter()
    write_bag(bag, sequence, BagSpec(storage=storage, depth_delay=0.01))
    total = sum(p.stat().st_size for p in ([bag] if bag.is_file() else bag.rglob("*")) if p.is_file())
    return {"bag_mb": total / 2**20, "write_s": time.perf_counter() - start}


def read_child(bag: Path) -> dict:
    """Index the bag and decode every frame; memory figures of this process."""
    import numpy as np

    from o2vmap.datasets import load

    imported = _rss_mb()
    start = time.perf_counter()
    ds = load(bag)
    indexed = _rss_mb()
    index_s = time.perf_counter() - start
    checksum = 0.0
    for frame in ds:
        checksum += float(np.asarray(frame.depth, np.float64).sum())
    return {
        "frames_read": len(ds),
        "index_s": index_s,
        "read_s": time.perf_counter() - start - index_s,
        "imports_rss_mb": imported,
        "indexed_rss_mb": indexed,
        "read_peak_rss_mb": _peak_mb(),
        "checksum": checksum,
    }


def map_child(bag: Path, frames: int, out: Path) -> dict:
    """Run ``o2vmap map BAG --frames 0:frames`` in this (fresh) process; its peak RSS and wall time."""
    from o2vmap import cli

    args = ["map", str(bag), "--out", str(out), "--quiet", "--save-every", "0", "--frames", f"0:{frames}"]
    args += ["--preset", "default"]
    args += [a for s in MAP_SETTINGS for a in ("--set", s)]
    start = time.perf_counter()
    code = cli.main(args)
    if code != 0:
        raise RuntimeError(f"o2vmap map exited {code}")
    return {"frames": frames, "peak_rss_mb": _peak_mb(), "wall_s": time.perf_counter() - start}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=1200)
    parser.add_argument("--loop", type=int, default=60, help="distinct rendered frames the bag cycles through")
    parser.add_argument("--size", default="320x240")
    parser.add_argument("--storage", default="ros1", choices=("ros1", "sqlite3", "mcap"))
    parser.add_argument("--no-map", action="store_true", help="only write and read the bag")
    parser.add_argument("--child", nargs=2, metavar=("MODE", "ARG"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        mode, arg = args.child
        if mode == "read":
            print(json.dumps(read_child(Path(arg))))
        elif mode == "map":
            bag, frames, out = arg.split("|")
            print(json.dumps(map_child(Path(bag), int(frames), Path(out))))
        return
    width, height = (int(x) for x in args.size.lower().split("x"))
    with tempfile.TemporaryDirectory(prefix="o2v_bag_bench_") as tmp:
        bag = Path(tmp) / ("long.bag" if args.storage == "ros1" else "long")
        result: dict = {"storage": args.storage, "frames": args.frames, "size": args.size}
        result.update(write(bag, args.frames, args.loop, (width, height), args.storage))
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "python"), os.environ.get("PYTHONPATH", "")])}

        def child(mode: str, arg: str) -> dict:
            out = subprocess.run(
                [sys.executable, __file__, "--child", mode, arg], env=env, capture_output=True, text=True, check=False
            )
            if out.returncode != 0:
                raise RuntimeError(out.stderr[-2000:])
            return json.loads(out.stdout.strip().splitlines()[-1])

        result["read"] = child("read", str(bag))
        if not args.no_map:
            short = max(1, args.frames // 4)
            result["map_short"] = child("map", f"{bag}|{short}|{Path(tmp) / 'run_short'}")
            result["map_long"] = child("map", f"{bag}|{args.frames}|{Path(tmp) / 'run_long'}")
            result["map_long_minus_short_mb"] = result["map_long"]["peak_rss_mb"] - result["map_short"]["peak_rss_mb"]
        result["read_peak_over_bag"] = result["read"]["read_peak_rss_mb"] / result["bag_mb"]
        print(json.dumps(result))


if __name__ == "__main__":
    main()
