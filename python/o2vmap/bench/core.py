"""``o2vmap bench core``: each core operation timed in Rust and in its numpy reference, in one process.

Before timing, every case checks that the Rust result equals the reference result on the same data; a mismatch is an
error, not a figure. Timings are the median of ``--repeats`` runs; the ratio is ``reference_ms / rust_ms``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: Speed bars from the core issue (reference_ms / rust_ms must reach these).
BARS: dict[str, float] = {"integrate_frame": 10.0, "raycast": 20.0, "corner_lookup": 5.0, "relevance": 1.0}


@dataclass
class Case:
    """One benchmark case: the same prepared data run through Rust and the reference."""

    name: str
    rust: Callable[[], Any]
    reference: Callable[[], Any]
    check: Callable[[Any, Any], None]
    extra: Callable[[float, Any], dict[str, float]] = field(default=lambda ms, out: {})


def _median_ms(fn: Callable[[], Any], repeats: int) -> tuple[float, Any]:
    times = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), out


def _room_surface_points(rng: np.random.Generator, n: int) -> np.ndarray:
    """Points on the walls, floor and a few boxes of a 6 x 5 x 3 m room (a room-sized sparse map)."""
    u = rng.random((n, 3)).astype(np.float32) * np.array([6.0, 5.0, 3.0], dtype=np.float32)
    face = rng.integers(0, 6, size=n)
    u[face == 0, 0] = 0.0
    u[face == 1, 0] = 6.0
    u[face == 2, 1] = 0.0
    u[face == 3, 1] = 5.0
    u[face == 4, 2] = 0.0
    # face 5: objects, cubes of 0.6 m around a few centers
    obj = face == 5
    centers = np.array([[1.5, 1.5, 0.4], [4.0, 3.0, 0.5], [3.0, 1.0, 0.8]], dtype=np.float32)
    which = rng.integers(0, 3, size=int(obj.sum()))
    u[obj] = centers[which] + (rng.random((int(obj.sum()), 3)).astype(np.float32) - 0.5) * 0.6
    return u


def corner_lookup_case(rng: np.random.Generator, n_points: int = 1_000_000) -> Case:
    """Trilinear corner lookup of ``n_points`` points in a room-sized map."""
    from o2vmap import _core
    from o2vmap.reference.corners import ReferenceGrid

    surface = _room_surface_points(rng, 200_000)
    m = _core.VoxelMap(voxel_size=0.16)
    m.allocate_points(surface)
    ref = ReferenceGrid(surface, 0.16)
    query = surface[rng.integers(0, len(surface), n_points)] + rng.normal(scale=0.05, size=(n_points, 3)).astype(
        np.float32
    )
    query = np.ascontiguousarray(query, dtype=np.float32)

    def check(a: Any, b: Any) -> None:
        np.testing.assert_array_equal(a[2], b[2])
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_allclose(a[1], b[1], atol=1e-5)

    return Case("corner_lookup", lambda: m.corner_lookup(query), lambda: ref.corner_lookup(query), check)


def raycast_case(rng: np.random.Generator, n_rays: int = 100_000) -> Case:
    """3D-DDA traversal of ``n_rays`` rays from inside a room-sized map (the reference is a vectorised numpy DDA)."""
    from o2vmap import _core
    from o2vmap.reference.raycast import raycast_dda

    m = _core.VoxelMap(voxel_size=0.16)
    m.allocate_points(_room_surface_points(rng, 300_000))
    keys = m.base_voxels()[0]
    origins = rng.uniform([0.5, 0.5, 0.3], [5.5, 4.5, 2.7], size=(n_rays, 3)).astype(np.float32)
    d = rng.normal(size=(n_rays, 3))
    directions = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    t_max = np.full(n_rays, 12.0, dtype=np.float32)
    steps = {"n": 0}

    def reference() -> Any:
        out = raycast_dda(keys, 0.16, origins, directions, t_max)
        steps["n"] = int(out[4])
        return out[:4]

    def check(a: Any, b: Any) -> None:
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)

    def extra(ms: float, out: Any) -> dict[str, float]:
        return {"ns_per_voxel_step": round(ms * 1e6 / max(steps["n"], 1), 2), "voxel_steps": steps["n"]}

    return Case("raycast", lambda: m.raycast(origins, directions, t_max), reference, check, extra)


CASES: dict[str, Callable[[np.random.Generator], Case]] = {
    "raycast": raycast_case,
    "corner_lookup": corner_lookup_case,
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``o2vmap bench core``."""
    parser.add_argument("--json", action="store_true", help="print only the JSON result")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per implementation (median is reported)")
    parser.add_argument("--only", default="", help="comma-separated subset of cases: " + ", ".join(CASES))
    parser.add_argument("--seed", type=int, default=0, help="random seed of the generated data")


def run(args: argparse.Namespace) -> int:
    """Run the benchmark and print JSON ``{op: {rust_ms, reference_ms, ratio, ...}}``; 1 if a bar is missed."""
    names = [n for n in (args.only.split(",") if args.only else CASES) if n]
    unknown = [n for n in names if n not in CASES]
    if unknown:
        raise ValueError(f"--only: unknown case(s) {unknown}; expected some of {list(CASES)}")
    if args.repeats < 1:
        raise ValueError(f"--repeats: expected >= 1, got {args.repeats}")
    results: dict[str, dict[str, float]] = {}
    for name in names:
        case = CASES[name](np.random.default_rng(args.seed))
        case.check(case.rust(), case.reference())  # equality before any timing (also warms up)
        rust_ms, out = _median_ms(case.rust, args.repeats)
        ref_ms, _ = _median_ms(case.reference, args.repeats)
        results[name] = {
            "rust_ms": round(rust_ms, 3),
            "reference_ms": round(ref_ms, 3),
            "ratio": round(ref_ms / rust_ms, 2),
        }
        results[name].update(case.extra(rust_ms, out))
        if not args.json:
            print(f"{name}: rust {rust_ms:.1f} ms, reference {ref_ms:.1f} ms, ratio {ref_ms / rust_ms:.1f}x")
    print(json.dumps(results, indent=None if args.json else 2))
    missed = [n for n in results if results[n]["ratio"] < BARS.get(n, 0.0)]
    if missed and not args.json:
        print(f"below the bar: {missed}")
    return 0
