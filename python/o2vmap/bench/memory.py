"""Memory benchmark (``o2vmap bench memory``): peak resident memory and run-folder size of a long ``o2vmap map``.

``o2vmap map`` runs in a child process on the first ``--frames`` frames (default 1000) of the 7-Scenes kitchen
(640x480) with the ``cpu`` preset (``--preset``, ``--set`` as for ``o2vmap map``). Reported:

- ``peak_rss_mb``: the child's peak resident memory (``ru_maxrss`` of ``wait4`` on that child: its own, not the
  benchmark's);
- ``rss_timeline_mb``: its resident memory sampled once a second (``VmRSS``), as ``[seconds, MB]`` pairs, cut to
  at most 60 points (with ``baseline_mb`` it says how much is the process and its models and how much grows with
  the frames);
- ``baseline_mb``: in a second child, the resident memory after the imports (``imports_mb``) and after
  ``Mapper(config)`` built the models (``models_mb``), with no frame mapped;
- ``run_folder_mb`` and ``files_mb`` (per file), and ``field_state_mb``: what the field file holds (``keyframes``,
  ``field`` tensors, ``optimizer`` states), from ``torch.load`` of it;
- ``seconds`` and ``fps`` of the mapping child; ``targets``: peak RSS < 3 GB and run folder < 100 MB for 1000
  frames of 640x480 (``met`` is only claimed for a run of at least 1000 frames; a shorter run says so and
  reports ``per_frame`` growth figures: RSS above the models' and run-folder megabytes per frame).

Prints one JSON object with ``--json``; timings depend on the machine's load, memory and sizes do not.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

TARGET_RSS_MB = 3000.0
"""Peak resident memory target for 1000 frames of 640x480 (issue 19)."""
TARGET_RUN_MB = 100.0
"""Run-folder size target for 1000 frames of 640x480."""
TARGET_FRAMES = 1000
"""Frames the targets are stated for."""
_MB = 1024.0 * 1024.0


@dataclass
class MemoryBenchOptions:
    """What ``o2vmap bench memory`` maps (its command-line options)."""

    data: Path = field(
        default_factory=lambda: Path(os.environ.get("O2V_DATA", "/work/shared/data")) / "7scenes-kitchen"
    )
    """The dataset (default: the 7-Scenes kitchen, 1000 frames of 640x480)."""
    frames: int = TARGET_FRAMES
    """Map the first ``frames`` frames."""
    preset: str = "cpu"
    """``o2vmap map --preset``."""
    overrides: list[str] = field(default_factory=list)
    """``o2vmap map --set`` values."""
    save_every: int = 50
    """``o2vmap map --save-every`` (its default)."""
    keep: Path | None = None
    """Write the run folder here and keep it (default: a temporary folder, removed)."""


def _rss_mb(pid: int) -> float | None:
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    match = re.search(r"^VmRSS:\s+(\d+) kB", text, re.MULTILINE)
    return int(match.group(1)) / 1024.0 if match else None


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    package_root = str(Path(__file__).resolve().parents[2])  # .../python
    env["PYTHONPATH"] = package_root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def map_child(options: MemoryBenchOptions, out: Path) -> dict[str, Any]:
    """Run ``o2vmap map`` in a child process; its peak RSS, RSS timeline, wall time and exit code."""
    command = [
        sys.executable,
        "-m",
        "o2vmap.cli",
        "map",
        str(options.data),
        "--out",
        str(out),
        "--frames",
        f"0:{options.frames}",
        "--preset",
        options.preset,
        "--save-every",
        str(options.save_every),
        "--quiet",
        *[x for item in options.overrides for x in ("--set", item)],
    ]
    start = time.perf_counter()
    child = subprocess.Popen(command, env=_child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    timeline: list[list[float]] = []
    done = threading.Event()

    def sample() -> None:
        while not done.wait(1.0):
            rss = _rss_mb(child.pid)
            if rss is not None:
                timeline.append([round(time.perf_counter() - start, 1), round(rss, 1)])

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    stdout, stderr = [], []
    readers = [
        threading.Thread(target=lambda: stdout.append(child.stdout.read()), daemon=True),  # type: ignore[union-attr]
        threading.Thread(target=lambda: stderr.append(child.stderr.read()), daemon=True),  # type: ignore[union-attr]
    ]
    for reader in readers:
        reader.start()
    _, status, usage = os.wait4(child.pid, 0)
    child.returncode = os.waitstatus_to_exitcode(status)
    done.set()
    for thread in (*readers, sampler):
        thread.join()
    seconds = time.perf_counter() - start
    if child.returncode != 0:
        tail = ("".join(stderr) or "".join(stdout)).strip().splitlines()[-5:]
        raise RuntimeError(f"bench memory: o2vmap map exited with {child.returncode}: {' | '.join(tail)}")
    return {
        "peak_rss_mb": usage.ru_maxrss / 1024.0,  # kB on Linux
        "timeline": timeline,
        "seconds": seconds,
        "output": "".join(stdout).strip().splitlines()[-1:] if stdout else [],
    }


_BASELINE = """
import json, re, sys, time
def rss():
    return int(re.search(r"^VmRSS:\\s+(\\d+) kB", open("/proc/self/status").read(), re.M).group(1)) / 1024.0
from o2vmap.io.config_file import build_config
import torch, o2vmap.mapper
imports = rss()
preset, overrides = sys.argv[1], json.loads(sys.argv[2])
config = build_config(None if preset == "default" else preset, None, overrides)
mapper = o2vmap.mapper.Mapper(config)
print(json.dumps({"imports_mb": imports, "models_mb": rss()}))
"""


def baseline_child(options: MemoryBenchOptions) -> dict[str, float]:
    """Resident memory of a child after the imports and after ``Mapper(config)`` (models built, nothing mapped)."""
    out = subprocess.run(
        [sys.executable, "-c", _BASELINE, options.preset, json.dumps(options.overrides)],
        env=_child_env(),
        capture_output=True,
        text=True,
        check=False,
    )
    if out.returncode != 0:
        raise RuntimeError(f"bench memory: the baseline child failed: {out.stderr.strip().splitlines()[-1:]}")
    return {k: round(float(v), 1) for k, v in json.loads(out.stdout.strip().splitlines()[-1]).items()}


def field_state_mb(path: Path) -> dict[str, float]:
    """Megabytes of tensors in a saved field state, by part: ``keyframes``, ``field``, ``optimizer``, ``other``."""
    import torch

    state = torch.load(path, map_location="cpu", weights_only=True)
    parts: dict[str, float] = {}

    def size(value: Any) -> int:
        if isinstance(value, torch.Tensor):
            return value.numel() * value.element_size()
        if isinstance(value, dict):
            return sum(size(v) for v in value.values())
        if isinstance(value, (list, tuple)):
            return sum(size(v) for v in value)
        return 0

    for key, value in state.items():
        name = key if key in ("keyframes", "field") else ("optimizer" if "optimizer" in key else "other")
        parts[name] = parts.get(name, 0.0) + size(value) / _MB
    parts["keyframe_count"] = float(len(state.get("keyframes", [])))
    return {k: round(v, 2) for k, v in parts.items()}


def run_memory_bench(options: MemoryBenchOptions, progress: Any = None) -> dict[str, Any]:
    """Map, measure, and return the JSON-able result (see the module docstring).

    Raises:
        ValueError: ``frames`` < 1 or a missing dataset folder.
        RuntimeError: A child process failed (its last lines are named).
    """
    if options.frames < 1:
        raise ValueError(f"--frames: expected >= 1, got {options.frames}")
    if not Path(options.data).is_dir():
        raise ValueError(f"--data: dataset folder not found: {options.data}")
    say = progress or (lambda *_: None)
    say("baseline: imports and models, no frame")
    baseline = baseline_child(options)
    with tempfile.TemporaryDirectory(prefix="o2v-bench-memory-") as tmp:
        out = options.keep if options.keep is not None else Path(tmp) / "run"
        say(f"mapping {options.frames} frames of {options.data} into {out}")
        mapped = map_child(options, out)
        files = {p.name: round(p.stat().st_size / _MB, 2) for p in sorted(out.iterdir()) if p.is_file()}
        run_mb = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / _MB
        field_files = sorted(out.glob("field.g*.pt"))
        state = field_state_mb(field_files[-1]) if field_files else {}
        stats_lines = (out / "stats.jsonl").read_text().splitlines()
        last = json.loads(stats_lines[-1]) if stats_lines else {}
    timeline = mapped["timeline"]
    if len(timeline) > 60:
        step = len(timeline) / 60.0
        timeline = [timeline[int(i * step)] for i in range(60)] + [timeline[-1]]
    result: dict[str, Any] = {
        "data": str(options.data),
        "frames": options.frames,
        "preset": options.preset,
        "overrides": list(options.overrides),
        "peak_rss_mb": round(mapped["peak_rss_mb"], 1),
        "baseline_mb": baseline,
        "run_folder_mb": round(run_mb, 2),
        "files_mb": files,
        "field_state_mb": state,
        "leaves": last.get("leaves"),
        "base_voxels": last.get("base_voxels"),
        "seconds": round(mapped["seconds"], 1),
        "fps": round(options.frames / mapped["seconds"], 3),
        "rss_timeline_mb": timeline,
    }
    full = options.frames >= TARGET_FRAMES
    result["targets"] = {
        "peak_rss_mb": TARGET_RSS_MB,
        "run_folder_mb": TARGET_RUN_MB,
        "frames": TARGET_FRAMES,
        "met": (result["peak_rss_mb"] < TARGET_RSS_MB and run_mb < TARGET_RUN_MB) if full else None,
        "note": "measured on the full run"
        if full
        else f"a shorter run ({options.frames} frames): the targets are for {TARGET_FRAMES}; see per_frame",
    }
    growth = max(result["peak_rss_mb"] - baseline["models_mb"], 0.0)
    result["per_frame"] = {
        "rss_growth_mb": round(growth / options.frames, 4),
        "run_folder_mb": round(run_mb / options.frames, 4),
    }
    return result
