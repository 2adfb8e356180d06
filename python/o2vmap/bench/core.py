"""Benchmark of the Rust core (``o2vmap bench core``): each operation in Rust and in its numpy reference.

Both run in one process.

Before timing, every case checks that the Rust result equals the reference result on the same data; a mismatch is an
error, not a figure. Timings are the median of ``--repeats`` runs; the ratio is ``reference_ms / rust_ms``.

Two cases time a whole job against the path it replaced (the "before" code is kept here): ``semantic_frame`` is one
semantic frame's integration (``integrate_observation``: one core call for voxels and instances, against
``integrate_frame`` + a numpy back-projection of the masks + ``observe_instances``), ``query_instances`` a text query's
top instances with their relevancy (one core call, against the core's top-k + a copy of the whole instance table to
numpy + the relevancy in numpy). ``memory`` reports bytes per observed leaf at D = 512 (f16 and f32), untimed.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: Speed bars from the core issues (reference_ms / rust_ms must reach these).
BARS: dict[str, float] = {
    "integrate_frame": 10.0,
    "raycast": 20.0,
    "corner_lookup": 5.0,
    "relevance": 1.0,
    "semantic_frame": 1.0,
    "query_instances": 1.0,
}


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


def _frame_640(rng: np.random.Generator, n_masks: int = 50, dim: int = 512) -> dict[str, np.ndarray]:
    """A 640x480 frame of a wall-and-objects scene, 3 nested mask scales (30 fine, 15 mid, 5 coarse masks)."""
    h, w = 480, 640
    v, u = np.mgrid[0:h, 0:w]
    depth = (2.5 + 0.4 * np.sin(u / 90.0) + 0.3 * (v / h)).astype(np.float32)
    blob = (u - 320) ** 2 + (v - 260) ** 2 < 120**2
    depth[blob] -= 0.8
    depth[rng.random((h, w)) < 0.05] = 0.0  # missing measurements
    fine = (v * 5 // h) * 6 + (u * 6 // w)
    mid = 30 + (v * 3 // h) * 5 + (u * 5 // w)
    coarse = 45 + (u * 5 // w)
    labels = np.stack([fine, mid, coarse]).astype(np.int32)
    labels[:, rng.random((h, w)) < 0.03] = -1
    feats = rng.normal(size=(n_masks, dim)).astype(np.float32)
    feats /= np.linalg.norm(feats, axis=1, keepdims=True)
    K = np.array([[585.0, 0, 320.0], [0, 585.0, 240.0], [0, 0, 1]], dtype=np.float32)
    pose = np.eye(4, dtype=np.float32)
    pose[:3, 3] = [0.3, -0.2, 0.1]
    conf = rng.uniform(0.5, 1.0, n_masks).astype(np.float32)
    return {"depth": depth, "K": K, "T_wc": pose, "label_maps": labels, "mask_features": feats, "mask_confidence": conf}


def integrate_frame_case(rng: np.random.Generator) -> Case:
    """One 640x480 frame (50 masks, D=512, 3 scales) integrated into a fresh map, splitting enabled."""
    from o2vmap import _core
    from o2vmap.reference.fusion import ReferenceMap

    frame = _frame_640(rng)
    cfg = {"voxel_size": 0.16, "max_depth": 1, "feature_dim": 512, "num_scales": 3}
    state: dict[str, Any] = {}

    def rust() -> Any:
        m = _core.VoxelMap(feature_precision="f32", **cfg)
        stats = m.integrate_frame(frame_index=0, **frame)
        state["rust"] = m
        return stats

    def reference() -> Any:
        r = ReferenceMap(**cfg)  # type: ignore[arg-type]
        stats = r.integrate_frame(frame_index=0, **frame)
        state["ref"] = r
        return stats

    def check(a: Any, b: Any) -> None:
        if a != b:
            raise AssertionError(f"integrate_frame stats differ: rust {a} vs reference {b}")
        ids, feats, obs = state["rust"].fused_features()
        rids, rfeats, robs = state["ref"].fused_features()
        np.testing.assert_array_equal(ids, rids)
        np.testing.assert_array_equal(obs, robs)
        np.testing.assert_allclose(feats[obs], rfeats[robs], atol=1e-4)

    def extra(ms: float, out: Any) -> dict[str, float]:
        return {
            "ns_per_pixel": round(ms * 1e6 / frame["depth"].size, 1),
            "splits": out["splits"],
            "votes": out["votes"],
        }

    return Case("integrate_frame", rust, reference, check, extra)


def relevance_case(rng: np.random.Generator, n_voxels: int = 200_000, dim: int = 512) -> Case:
    """LERF relevancy of 4 text features over ``n_voxels`` observed leaves (reference: numpy on fused features)."""
    from o2vmap import _core
    from o2vmap.reference.relevance import relevance

    side = int(np.ceil(n_voxels ** (1 / 3)))
    g = np.stack(np.meshgrid(*(np.arange(side),) * 3, indexing="ij"), -1).reshape(-1, 3)[:n_voxels]
    points = ((g + 0.5) * 0.16).astype(np.float32)
    m = _core.VoxelMap(voxel_size=0.16, feature_dim=dim, queue_capacity=1, max_depth=0)
    n_masks = 64
    feats = rng.normal(size=(n_masks, dim)).astype(np.float32)
    labels = np.full((3, n_voxels), -1, dtype=np.int32)
    labels[0] = rng.integers(0, n_masks, n_voxels)
    m.integrate_points(points, labels, feats, np.ones(n_masks, np.float32), 0)
    _, fused, observed = m.fused_features(0)
    text = rng.normal(size=(4, dim)).astype(np.float32)
    negatives = rng.normal(size=(4, dim)).astype(np.float32)

    def check(a: Any, b: Any) -> None:
        np.testing.assert_allclose(a[1], b[0], atol=2e-3)

    return Case(
        "relevance",
        lambda: m.relevance(text, negatives),
        lambda: relevance(fused[:, None, :], observed[:, None], text, negatives),
        check,
    )


def integrate_observation_two_step(
    voxel_map: Any,
    depth: np.ndarray,
    K: np.ndarray,
    pose: np.ndarray,
    observation: Any,
    frame_index: int,
    point_stride: int = 2,
) -> tuple[dict[str, Any], np.ndarray]:
    """The semantic frame integration before the one-call path (the "before" of ``semantic_frame``).

    ``integrate_frame`` back-projects the depth in the core, then numpy back-projects it again (float64, every mask's
    pixels) for the instance points, which go back to the core through ``observe_instances``.
    """
    from o2vmap.perception.masks import to_label_maps
    from o2vmap.semantic.integrate import backproject_masks

    cfg = voxel_map.config
    depth = np.ascontiguousarray(depth, dtype=np.float32)
    K32 = np.ascontiguousarray(K, dtype=np.float32)
    T32 = np.ascontiguousarray(pose, dtype=np.float32)
    labels = to_label_maps(observation.masks, num_scales=int(cfg["num_scales"]), min_area=0)
    stats: dict[str, Any] = dict(
        voxel_map.integrate_frame(
            depth, K32, T32, labels, observation.features, observation.confidence, int(frame_index)
        )
    )
    offsets, points = backproject_masks(
        observation.masks.masks, depth, K, pose, point_stride, float(cfg["depth_min"]), float(cfg["depth_max"])
    )
    ids, merged = voxel_map.observe_instances(
        observation.features, observation.confidence, offsets, points, int(frame_index)
    )
    stats["masks"] = len(observation.masks)
    stats["instances_observed"] = int((ids >= 0).sum())
    stats["instances_merged"] = int(merged.sum())
    stats["instances_new"] = int(((ids >= 0) & ~merged).sum())
    return stats, ids


def query_instances_before(
    voxel_map: Any, text_feature: np.ndarray, negative_features: np.ndarray, top_k: int = 5
) -> list[Any]:
    """A text query's top instances before the one-call path (the "before" of ``query_instances``).

    The core ranks the instances, then the whole instance table is copied to numpy (``instances()``) to compute the
    hits' relevancy in numpy.
    """
    from o2vmap.perception.relevancy import relevancy
    from o2vmap.semantic.queries import InstanceHit

    if voxel_map.num_instances == 0:
        return []
    text = np.ascontiguousarray(np.asarray(text_feature, dtype=np.float32).reshape(1, -1))
    ids, scores, cen, lo, hi = voxel_map.query_instances(text, int(top_k))[:5]
    ids, scores, cen, lo, hi = ids[0], scores[0], cen[0], lo[0], hi[0]
    keep = ids >= 0
    feats = voxel_map.instances()["features"][ids[keep]]
    rel = relevancy(feats, text, negative_features)[:, 0]
    return [
        InstanceHit(int(i), float(s), c.copy(), a.copy(), b.copy(), float(r))
        for i, s, c, a, b, r in zip(ids[keep], scores[keep], cen[keep], lo[keep], hi[keep], rel, strict=True)
    ]


def _semantic_observation_640(rng: np.random.Generator, dim: int = 512) -> tuple[dict[str, np.ndarray], Any]:
    """The 640x480 frame of :func:`_frame_640` with its 50 masks (3 nested scales) as a perception result."""
    from o2vmap.perception.masks import MaskSet
    from o2vmap.semantic.integrate import SemanticObservation

    frame = _frame_640(rng, dim=dim)
    labels = frame["label_maps"]
    masks = np.stack([(labels == j).any(axis=0) for j in range(len(frame["mask_confidence"]))])
    scores = np.repeat(np.float32([3.0, 2.0, 1.0]), [30, 15, 5])  # fine masks first per pixel, as the label maps
    observation = SemanticObservation(
        MaskSet.from_masks(masks, scores), frame["mask_features"], frame["mask_confidence"]
    )
    return frame, observation


def semantic_frame_case(rng: np.random.Generator) -> Case:
    """One semantic 640x480 frame (50 masks, D=512): one core call against the two-step path it replaced."""
    from o2vmap import _core
    from o2vmap.semantic.integrate import integrate_observation

    frame, observation = _semantic_observation_640(rng)
    cfg = {"voxel_size": 0.16, "max_depth": 1, "feature_dim": 512, "num_scales": 3}
    state: dict[str, Any] = {}

    def run(integrate: Callable[..., Any], key: str) -> Any:
        m = _core.VoxelMap(**cfg)
        out = integrate(m, frame["depth"], frame["K"], frame["T_wc"], observation, 0, point_stride=2)
        state[key] = m
        return out

    def check(a: Any, b: Any) -> None:
        (stats, ids), (old_stats, old_ids) = a, b
        np.testing.assert_array_equal(ids, old_ids)
        for key, value in old_stats.items():
            if stats[key] != value:
                raise AssertionError(f"semantic_frame: {key} is {stats[key]}, before {value}")
        new, old = state["new"], state["old"]
        np.testing.assert_array_equal(new.leaf_ids(), old.leaf_ids())
        _, feats, obs = new.fused_features()
        _, old_feats, old_obs = old.fused_features()
        np.testing.assert_array_equal(obs, old_obs)
        np.testing.assert_array_equal(feats, old_feats)
        table, old_table = new.instances(), old.instances()
        for key, value in old_table.items():
            np.testing.assert_allclose(table[key], value, rtol=1e-6, atol=1e-5, err_msg=key)

    def extra(ms: float, out: Any) -> dict[str, float]:
        return {"instances": int(out[0]["instances_observed"]), "masks": len(observation.masks)}

    return Case(
        "semantic_frame",
        lambda: run(integrate_observation, "new"),
        lambda: run(integrate_observation_two_step, "old"),
        check,
        extra,
    )


def query_instances_case(rng: np.random.Generator, n_instances: int = 2000, dim: int = 512) -> Case:
    """Top-5 instances of one text query with relevancy over ``n_instances`` instances: one core call vs before."""
    from o2vmap import _core
    from o2vmap.semantic.queries import query_instances

    m = _core.VoxelMap(feature_dim=dim, instance_min_points=1, instance_alpha=1e6)
    feats = rng.normal(size=(n_instances, dim)).astype(np.float32)
    centroids = rng.uniform(-10, 10, size=(n_instances, 3)).astype(np.float32)
    counts = np.full(n_instances, 100, np.int64)
    m.observe_instance_boxes(
        feats, np.ones(n_instances, np.float32), centroids, centroids - 0.2, centroids + 0.2, counts, 0
    )
    text = feats[7] + rng.normal(scale=0.3, size=dim).astype(np.float32)
    negatives = rng.normal(size=(4, dim)).astype(np.float32)

    def check(a: Any, b: Any) -> None:
        assert [h.id for h in a] == [h.id for h in b], "query_instances: different hits"
        np.testing.assert_allclose([h.score for h in a], [h.score for h in b], atol=1e-6)
        np.testing.assert_allclose([h.relevancy for h in a], [h.relevancy for h in b], atol=1e-5)

    return Case(
        "query_instances",
        lambda: query_instances(m, text, negatives, 5),
        lambda: query_instances_before(m, text, negatives, 5),
        check,
        lambda ms, out: {"instances": n_instances},
    )


def memory_report(rng: np.random.Generator, dim: int = 512, frames: int = 4) -> dict[str, float]:
    """Bytes per observed leaf at feature dimension ``dim`` in f16 and f32, after ``frames`` semantic frames."""
    from o2vmap import _core
    from o2vmap.semantic.integrate import integrate_observation

    frame, observation = _semantic_observation_640(rng, dim=dim)
    out: dict[str, float] = {"feature_dim": dim}
    for precision in ("f16", "f32"):
        m = _core.VoxelMap(feature_dim=dim, feature_precision=precision)
        for i in range(frames):
            pose = frame["T_wc"].copy()
            pose[0, 3] += 0.1 * i  # a slowly moving camera: new and revisited voxels
            integrate_observation(m, frame["depth"], frame["K"], pose, observation, i)
        mem = m.memory_bytes()
        leaves = max(int(mem["observed_leaves"]), 1)
        out[f"bytes_per_observed_leaf_{precision}"] = round(mem["total"] / leaves, 1)
        out[f"feature_bytes_per_observed_leaf_{precision}"] = round(mem["feature_bytes"] / leaves, 1)
        out[f"observed_leaves_{precision}"] = leaves
    return out


CASES: dict[str, Callable[[np.random.Generator], Case]] = {
    "integrate_frame": integrate_frame_case,
    "raycast": raycast_case,
    "corner_lookup": corner_lookup_case,
    "relevance": relevance_case,
    "semantic_frame": semantic_frame_case,
    "query_instances": query_instances_case,
}

#: Untimed reports (name -> function of the generator returning figures).
REPORTS: dict[str, Callable[[np.random.Generator], dict[str, float]]] = {"memory": memory_report}


def run_cases(
    names: list[str] | None = None, repeats: int = 3, seed: int = 0, progress: Callable[[str], None] | None = None
) -> dict[str, dict[str, float]]:
    """Check and time the cases: ``{name: {rust_ms, reference_ms, ratio, ...}}``; reports give their figures.

    Each case's Rust result is compared with its reference on the same data first (a mismatch raises
    AssertionError); timings are medians of ``repeats`` runs. A name of :data:`REPORTS` gives that report's
    (untimed) figures instead.

    Args:
        names: Cases and reports to run (default all of :data:`CASES` and :data:`REPORTS`, in order).
        repeats: Timed runs per implementation.
        seed: Seed of the generated data.
        progress: Called with one line per case.

    Returns:
        The results by case.

    Raises:
        ValueError: An unknown case name or ``repeats < 1``.
    """
    names = [*CASES, *REPORTS] if names is None else list(names)
    unknown = [n for n in names if n not in CASES and n not in REPORTS]
    if unknown:
        raise ValueError(f"unknown case(s) {unknown}; expected some of {[*CASES, *REPORTS]}")
    if repeats < 1:
        raise ValueError(f"repeats: expected >= 1, got {repeats}")
    results: dict[str, dict[str, float]] = {}
    for name in names:
        if name in REPORTS:
            results[name] = REPORTS[name](np.random.default_rng(seed))
            if progress is not None:
                progress(f"{name}: {results[name]}")
            continue
        case = CASES[name](np.random.default_rng(seed))
        case.check(case.rust(), case.reference())  # equality before any timing (also warms up)
        rust_ms, out = _median_ms(case.rust, repeats)
        ref_ms, _ = _median_ms(case.reference, repeats)
        results[name] = {
            "rust_ms": round(rust_ms, 3),
            "reference_ms": round(ref_ms, 3),
            "ratio": round(ref_ms / rust_ms, 2),
        }
        results[name].update(case.extra(rust_ms, out))
        if progress is not None:
            progress(f"{name}: rust {rust_ms:.1f} ms, reference {ref_ms:.1f} ms, ratio {ref_ms / rust_ms:.1f}x")
    return results


def below_bars(results: dict[str, dict[str, float]]) -> list[str]:
    """The cases whose ratio is below their bar in :data:`BARS`."""
    return [n for n in results if n in CASES and results[n]["ratio"] < BARS.get(n, 0.0)]
