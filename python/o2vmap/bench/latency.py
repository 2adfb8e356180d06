"""Latency benchmark (``o2vmap bench latency``): what a user waits for on a saved run.

On a run folder (``--run``; default: the first ``--frames`` 30 frames of the 7-Scenes kitchen mapped with the ``cpu``
preset into a temporary folder first), reported:

- ``cold_query_s``: ``o2vmap query RUN TEXT --json`` as a fresh process, wall time from start to exit, median of
  ``--repeats`` (3) runs, each with an empty encoded-query cache (so the text model is loaded every time);
  ``cold_query_cached_s``: the same with the cache kept from the first run (the text model is not loaded);
  ``reference_cold_query_s``: a fresh process doing what ``o2vmap query`` did before lazy loading (the whole
  embedder, transformers' text model and the field built, :func:`o2vmap.io.run_folder.load_mapper`), and
  ``cold_query_speedup`` = reference / cold;
- ``warm_query_ms``: :meth:`~o2vmap.mapper.Mapper.query` of a phrase asked before, in a process that loaded the
  run once (median of 50); ``warm_new_query_ms``: a phrase not asked before (text encoding included; median of 10
  phrases); ``reference_new_query_ms``: the same phrases through transformers' model on one torch thread, in the
  same process, and the ratio;
- ``viewer_serve_s``: ``o2vmap view RUN --port 0`` as a fresh process, wall time until its page answers an HTTP
  request (the field's colors and mesh are added behind it: ``viewer_mesh_s`` is when they were, read from its
  output), median of ``--viewer-repeats`` (1) runs;
- ``targets``: cold < 3 s, warm < 10 ms, viewer < 10 s, and whether each was met.

Timings depend on the machine's load (a shared 2-core machine here): the reference runs are in the same call.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

TARGETS = {"cold_query_s": 3.0, "warm_query_ms": 10.0, "viewer_serve_s": 10.0}
"""Issue 19's targets."""
_NEW_TEXTS = [f"a {w} on the table" for w in ("mug", "kettle", "toaster", "plate", "bowl", "knife", "sponge")] + [
    "the sink",
    "a wooden chair",
    "a picture on the wall",
]

_REFERENCE = """
import sys, time
from o2vmap.io.run_access import NoSegmenter
from o2vmap.io.run_folder import load_mapper
from o2vmap.perception import sentence
real = sentence.get_sentence_encoder
sentence.get_sentence_encoder = lambda d=None, dev="cpu", backend="auto": real(d, dev, "transformers")
mapper, _ = load_mapper(sys.argv[1], segmenter=NoSegmenter())
mapper.trainer
print(mapper.query(sys.argv[2], top_k=5)[0].id if mapper.map.num_instances else -1)
"""
"""What ``o2vmap query`` did before lazy loading: the whole embedder, transformers' text model, the field."""


def _env(cache: Path | None) -> dict[str, str]:
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    if cache is not None:
        env["O2VMAP_CACHE"] = str(cache)
    return env


def _timed(command: list[str], env: dict[str, str]) -> float:
    start = time.perf_counter()
    out = subprocess.run(command, env=env, capture_output=True, text=True, check=False)
    seconds = time.perf_counter() - start
    if out.returncode != 0:
        tail = (out.stderr or out.stdout).strip().splitlines()[-3:]
        raise RuntimeError(f"bench latency: {' '.join(command[:4])} ... exited {out.returncode}: {' | '.join(tail)}")
    return seconds


def cold_queries(run: Path, text: str, repeats: int, work: Path) -> dict[str, float]:
    """Fresh-process query times: without a cache, with the cache, and the eager reference."""
    query = [sys.executable, "-m", "o2vmap.cli", "query", str(run), text, "--json"]
    uncached = []
    for k in range(repeats):
        cache = work / f"cache_empty_{k}"
        uncached.append(_timed(query, _env(cache)))
        if k < repeats - 1:
            shutil.rmtree(cache, ignore_errors=True)
    kept = work / f"cache_empty_{repeats - 1}"  # filled by the last uncached run
    cached = [_timed(query, _env(kept)) for _ in range(repeats)]
    reference = [_timed([sys.executable, "-c", _REFERENCE, str(run), text], _env(work / "ref")) for _ in range(repeats)]
    cold, ref = statistics.median(uncached), statistics.median(reference)
    return {
        "cold_query_s": round(cold, 3),
        "cold_query_runs_s": [round(x, 3) for x in uncached],
        "cold_query_cached_s": round(statistics.median(cached), 3),
        "reference_cold_query_s": round(ref, 3),
        "cold_query_speedup": round(ref / cold, 2),
    }


def warm_queries(run: Path, text: str, work: Path) -> dict[str, float]:
    """In-process query times of a loaded run (asked before; new phrases) and the transformers reference."""
    os.environ["O2VMAP_CACHE"] = str(work / "cache_warm")  # this process's own, empty cache
    from o2vmap.io.run_access import load_run_for_queries
    from o2vmap.perception.sentence import get_sentence_encoder

    mapper, _ = load_run_for_queries(run)
    mapper.query(text)
    repeated = []
    for _ in range(50):
        start = time.perf_counter()
        mapper.query(text)
        repeated.append((time.perf_counter() - start) * 1000)
    fresh = []
    for phrase in _NEW_TEXTS:
        start = time.perf_counter()
        mapper.query(phrase)
        fresh.append((time.perf_counter() - start) * 1000)
    import torch

    torch.set_num_threads(1)  # as the numpy path's one BLAS thread (and the cpu preset's num_threads)
    reference = get_sentence_encoder(backend="transformers")
    reference.encode(["warm up"])
    ref = []
    for phrase in _NEW_TEXTS:
        start = time.perf_counter()
        reference.encode([phrase + " "])  # not memoised: a phrase it has not seen
        ref.append((time.perf_counter() - start) * 1000)
    new, ref_ms = statistics.median(fresh), statistics.median(ref)
    return {
        "warm_query_ms": round(statistics.median(repeated), 3),
        "warm_new_query_ms": round(new, 2),
        "reference_new_query_ms": round(ref_ms, 2),
        "new_query_speedup": round(ref_ms / new, 2),
        "embedder": str(getattr(mapper.embedder, "name", "")),
    }


def viewer_serve(run: Path, work: Path, timeout: float = 300.0) -> dict[str, float | None]:
    """Seconds from starting ``o2vmap view RUN --port 0`` until its page answers, and until its mesh was added."""
    command = [sys.executable, "-u", "-m", "o2vmap.cli", "view", str(run), "--port", "0"]
    start = time.perf_counter()
    child = subprocess.Popen(
        command, env=_env(work / "cache_view"), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    served: float | None = None
    mesh: float | None = None
    try:
        url = None
        assert child.stdout is not None
        for line in child.stdout:  # the line naming the address comes when the server listens
            match = re.search(r"at (http://\S+)", line)
            if match:
                url = match.group(1)
                break
        if url is None:
            raise RuntimeError(f"bench latency: o2vmap view exited with {child.wait()} before serving")
        while served is None and time.perf_counter() - start < timeout:
            try:
                with urllib.request.urlopen(url, timeout=5) as response:
                    if response.status == 200:
                        served = time.perf_counter() - start
            except OSError:
                time.sleep(0.05)
        for line in child.stdout:
            if "field colors" in line and "added" in line:
                mesh = time.perf_counter() - start
                break
            if time.perf_counter() - start > timeout:
                break
    finally:
        child.terminate()
        try:
            child.wait(timeout=10)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()
    return {"viewer_serve_s": None if served is None else round(served, 3), "viewer_mesh_s": mesh and round(mesh, 3)}


def map_run(out: Path, frames: int, data: Path) -> float:
    """Map the first ``frames`` frames of ``data`` with the ``cpu`` preset into ``out``; seconds taken."""
    command = [sys.executable, "-m", "o2vmap.cli", "map", str(data), "--out", str(out), "--frames", f"0:{frames}"]
    return _timed([*command, "--quiet"], _env(None))


def run_latency_bench(
    run: Path | None,
    *,
    text: str = "table",
    repeats: int = 3,
    viewer_repeats: int = 1,
    frames: int = 30,
    data: Path | None = None,
    progress: Any = None,
) -> dict[str, Any]:
    """Measure (see the module docstring) and return the JSON-able result.

    Raises:
        ValueError: A bad count, or a run or dataset folder that does not exist.
        RuntimeError: A child process failed (its last lines are named).
    """
    for name, value in (("--repeats", repeats), ("--viewer-repeats", viewer_repeats), ("--frames", frames)):
        if value < 1:
            raise ValueError(f"{name}: expected >= 1, got {value}")
    say = progress or (lambda *_: None)
    data = data or Path(os.environ.get("O2V_DATA", "/work/shared/data")) / "7scenes-kitchen"
    result: dict[str, Any] = {"text": text}
    with tempfile.TemporaryDirectory(prefix="o2v-bench-latency-") as tmp:
        work = Path(tmp)
        if run is None:
            if not data.is_dir():
                raise ValueError(f"--data: dataset folder not found: {data}")
            run = work / "run"
            say(f"mapping {frames} frames of {data} (cpu preset)")
            result["mapped_frames"] = frames
            result["map_s"] = round(map_run(run, frames, data), 1)
        elif not Path(run).is_dir():
            raise ValueError(f"--run: run folder not found: {run}")
        result["run"] = str(run)
        say("cold queries")
        result.update(cold_queries(Path(run), text, repeats, work))
        say("warm queries")
        result.update(warm_queries(Path(run), text, work))
        say("viewer")
        views = [viewer_serve(Path(run), work) for _ in range(viewer_repeats)]
        serve = [v["viewer_serve_s"] for v in views if v["viewer_serve_s"] is not None]
        result["viewer_serve_s"] = round(statistics.median(serve), 3) if serve else None
        meshes = [v["viewer_mesh_s"] for v in views if v["viewer_mesh_s"] is not None]
        result["viewer_mesh_s"] = round(statistics.median(meshes), 3) if meshes else None
    result["targets"] = {
        key: {"target": bar, "met": result.get(key) is not None and result[key] < bar} for key, bar in TARGETS.items()
    }
    return result


def dumps(result: dict[str, Any]) -> str:
    """One JSON line."""
    return json.dumps(result)
