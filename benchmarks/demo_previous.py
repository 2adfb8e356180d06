"""The demo (``o2vmap demo``) with today's ``cpu`` preset and with the preset as it was when issue 21 was filed.

Usage (from the repository root, with ``PYTHONPATH=python``)::

    python3 benchmarks/demo_previous.py --out /tmp/o2/demo_compare [--order after,before] [--repeats 1]

Runs :func:`o2vmap.demo.run_demo` (the tabletop scene, 40 frames at 320x240, MobileSAM + ConSE) once per preset
and repeat, in one process, in the given order: ``after`` is :meth:`MapperConfig.preset("cpu")`, ``before`` is
:func:`o2vmap.bench.online.previous_cpu_config` (every 10th frame, ``add_frame`` waiting, the MobileSAM torch
encoder, 64 prompts per batch, ConSE in torch). Each run builds its own models (the demo does), so the first
run also pays the one-time loading. Prints and writes one JSON object: per run the total seconds, the mapping
fps, the perceived frames, each query's IoU and their mean, and the load average before and after. With the
new preset the perceived frames (and so the IoU) depend on timing: repeat to see the spread.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import time
from pathlib import Path
from typing import Any
from unittest import mock


def _run(name: str, out: Path) -> dict[str, Any]:
    from o2vmap.bench.online import previous_cpu_config
    from o2vmap.config import MapperConfig
    from o2vmap.demo import run_demo

    load = list(os.getloadavg())
    start = time.perf_counter()
    if name == "before":
        previous = previous_cpu_config()
        original = MapperConfig.preset

        def preset(preset_name: str, **changes: Any) -> MapperConfig:
            if preset_name != "cpu":
                return original(preset_name, **changes)
            config = copy.deepcopy(previous)
            return config.replace(**changes) if changes else config

        with mock.patch.object(MapperConfig, "preset", staticmethod(preset)):
            report = run_demo(out)
    else:
        report = run_demo(out)
    seconds = time.perf_counter() - start
    mapping = report["mapping"]
    return {
        "preset": name,
        "seconds": seconds,
        "report_seconds": report["seconds"],
        "fps": report["fps"],
        "perceived": mapping.get("semantic_frames"),
        "perception": mapping.get("perception"),
        "per_query_iou": report["per_query_iou"],
        "mean_iou": report["mean_iou"],
        "load_average": [load, list(os.getloadavg())],
    }


def main(argv: list[str] | None = None) -> int:
    """Run the demo with both presets and write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="folder of the demo outputs (one per run)")
    parser.add_argument("--order", default="after,before", help="comma list of after / before (default after,before)")
    parser.add_argument("--repeats", type=int, default=1, help="runs per preset (default 1)")
    parser.add_argument("--json-out", type=Path, default=None, help="write the JSON here")
    args = parser.parse_args(argv)
    order = [n.strip() for n in args.order.split(",") if n.strip()]
    if not order or any(n not in ("after", "before") for n in order):
        raise SystemExit(f"--order: expected a comma list of after / before, got {args.order!r}")
    if args.repeats < 1:
        raise SystemExit(f"--repeats: expected >= 1, got {args.repeats}")
    runs = []
    for r in range(args.repeats):
        for name in order:
            run = _run(name, args.out / f"{name}_{r}")
            print(
                f"{name}: {run['seconds']:.1f} s, fps {run['fps']:.3f}, perceived {run['perceived']}, "
                f"mean IoU {run['mean_iou']}",
                file=sys.stderr,
                flush=True,
            )
            runs.append(run)
    result = {
        "command": "python3 benchmarks/demo_previous.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "cpus": os.cpu_count(),
        "runs": runs,
    }
    text = json.dumps(result, indent=1, default=str)
    if args.json_out is not None:
        args.json_out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
