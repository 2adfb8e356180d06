"""The bad-input catalogue of the core binding (issue 17), one row per input and the error it must give.

Every row names the argument in the message (``match``); a refused call leaves the map unchanged.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from o2vmap import _core
from o2vmap._core import VoxelMap

D = 8
F32 = np.float32


def _map() -> VoxelMap:
    vm = VoxelMap(feature_dim=D, num_scales=1, instance_min_points=1)
    vm.allocate_points(np.array([[0.05, 0.05, 0.05]], F32))
    return vm


def _frame() -> dict[str, Any]:
    depth = np.full((4, 5), 1.0, F32)
    return dict(
        depth=depth,
        K=np.array([[10.0, 0, 2.0], [0, 10.0, 1.5], [0, 0, 1]], F32),
        T_wc=np.eye(4, dtype=F32),
        label_maps=np.zeros((1, 4, 5), np.int32),
        mask_features=np.ones((1, D), F32),
        mask_confidence=np.ones(1, F32),
        frame_index=0,
    )


def _rays() -> dict[str, Any]:
    return dict(
        origins=np.zeros((2, 3), F32),
        directions=np.tile(np.array([1.0, 0, 0], F32), (2, 1)),
        t_max=np.ones(2, F32),
        depth=np.ones(2, F32),
        n_stratified=4,
        n_surface=2,
    )


def _instances(points: np.ndarray | None = None) -> tuple[Any, ...]:
    pts = np.full((30, 3), 0.5, F32) if points is None else points
    return np.ones((1, D), F32), np.ones(1, F32), np.array([0, len(pts)], np.int64), pts


def _far_points() -> np.ndarray:
    pts = np.full((30, 3), 0.5, F32)
    pts[4] = [1e9, 0.0, 0.0]  # finite, but beyond the grid (integrate_points rejects it as out of range)
    return pts


def _boxes(centroid: float = 0.5) -> tuple[Any, ...]:
    c = np.full((1, 3), centroid, F32)
    return np.ones((1, D), F32), np.ones(1, F32), c, c - 0.1, c + 0.1, np.array([30], np.int64)


# (name, call on a fresh map, exception, text the message must contain)
ROWS: list[tuple[str, Callable[[VoxelMap], Any], type[Exception], str]] = [
    # observe_instances applies the grid range rule of integrate_points
    ("points at 1e9 m", lambda m: m.observe_instances(*_instances(_far_points()), 0), ValueError, "points"),
    ("centroid at 1e9 m", lambda m: m.observe_instance_boxes(*_boxes(1e9), 0), ValueError, "centroids"),
    ("observe_instances frame_index=-1", lambda m: m.observe_instances(*_instances(), -1), ValueError, "frame_index"),
    ("observe_instance_boxes frame_index=-1", lambda m: m.observe_instance_boxes(*_boxes(), -1), ValueError, "frame"),
    # frame_index: a ValueError naming it, not an OverflowError
    (
        "integrate_frame frame_index=-1",
        lambda m: m.integrate_frame(**{**_frame(), "frame_index": -1}),
        ValueError,
        "frame_index",
    ),
    (
        "integrate_frame frame_index=2**32",
        lambda m: m.integrate_frame(**{**_frame(), "frame_index": 2**32}),
        ValueError,
        "frame_index",
    ),
    (
        "integrate_frame frame_index=1.5",
        lambda m: m.integrate_frame(**{**_frame(), "frame_index": 1.5}),
        TypeError,
        "frame_index",
    ),
    (
        "integrate_points frame_index=-1",
        lambda m: m.integrate_points(
            np.zeros((1, 3), F32), np.zeros((1, 1), np.int32), np.ones((1, D), F32), np.ones(1, F32), -1
        ),
        ValueError,
        "frame_index",
    ),
    # unsigned parameters: negative values are a ValueError naming the argument
    (
        "sample_rays n_stratified=-1",
        lambda m: m.sample_rays(**{**_rays(), "n_stratified": -1}),
        ValueError,
        "n_stratified",
    ),
    ("sample_rays n_surface=-1", lambda m: m.sample_rays(**{**_rays(), "n_surface": -1}), ValueError, "n_surface"),
    ("sample_rays seed=-1", lambda m: m.sample_rays(**_rays(), seed=-1), ValueError, "seed"),
    ("sample_rays seed=2**64", lambda m: m.sample_rays(**_rays(), seed=2**64), ValueError, "seed"),
    ("sample_rays seed=2**200", lambda m: m.sample_rays(**_rays(), seed=2**200), ValueError, "seed"),
    (
        "sample_rays n_stratified=2.5",
        lambda m: m.sample_rays(**{**_rays(), "n_stratified": 2.5}),
        TypeError,
        "n_stratified",
    ),
    ("query_instances top_k=-1", lambda m: m.query_instances(np.ones((1, D), F32), -1), ValueError, "top_k"),
    ("query_instances top_k='3'", lambda m: m.query_instances(np.ones((1, D), F32), "3"), TypeError, "top_k"),
    (
        "query_instances no negatives",
        lambda m: m.query_instances(np.ones((1, D), F32), 3, np.ones((0, D), F32)),
        ValueError,
        "negative_features",
    ),
    ("set_budget max_leaves=-1", lambda m: m.set_budget(max_leaves=-1), ValueError, "max_leaves"),
    (
        "allocate_points origin NaN",
        lambda m: m.allocate_points(np.zeros((1, 3), F32), np.full(3, np.nan, F32)),
        ValueError,
        "origin",
    ),
    (
        "allocate_points origin (2,)",
        lambda m: m.allocate_points(np.zeros((1, 3), F32), np.zeros(2, F32)),
        ValueError,
        "origin",
    ),
]

CONSTRUCTOR_ROWS: list[tuple[dict[str, Any], type[Exception], str]] = [
    ({"max_depth": -1}, ValueError, "max_depth"),
    ({"max_depth": 7}, ValueError, "max_depth"),
    ({"feature_dim": -1}, ValueError, "feature_dim"),
    ({"num_scales": -3}, ValueError, "num_scales"),
    ({"queue_capacity": -1}, ValueError, "queue_capacity"),
    ({"split_min_pixels": -1}, ValueError, "split_min_pixels"),
    ({"instance_min_points": -1}, ValueError, "instance_min_points"),
    ({"max_leaves": -5}, ValueError, "max_leaves"),
    ({"max_feature_bytes": -1}, ValueError, "max_feature_bytes"),
    ({"max_leaves": 2.5}, TypeError, "max_leaves"),
    ({"feature_dim": "512"}, TypeError, "feature_dim"),
]

MODULE_ROWS: list[tuple[str, Callable[[], Any], type[Exception], str]] = [
    ("set_num_threads(-1)", lambda: _core.set_num_threads(-1), ValueError, "n"),
    (
        "hash_grid_corners table_size=-1",
        lambda: _core.hash_grid_corners(np.zeros((1, 3), F32), [0.1], -1),
        ValueError,
        "table_size",
    ),
    (
        "scatter_weighted_rows num_rows=-1",
        lambda: _core.scatter_weighted_rows(
            np.zeros((1, 1, 8), np.int64), np.zeros((1, 1, 8), F32), np.zeros((1, 1, 2), F32), -1
        ),
        ValueError,
        "num_rows",
    ),
]


@pytest.mark.parametrize(("name", "call", "exc", "needle"), ROWS, ids=[r[0] for r in ROWS])
def test_bad_method_input(name: str, call: Callable[[VoxelMap], Any], exc: type[Exception], needle: str) -> None:
    vm = _map()
    before = vm.to_bytes()
    with pytest.raises(exc, match=needle):
        call(vm)
    assert vm.to_bytes() == before, f"{name} changed the map"


@pytest.mark.parametrize(("kwargs", "exc", "needle"), CONSTRUCTOR_ROWS, ids=[str(r[0]) for r in CONSTRUCTOR_ROWS])
def test_bad_constructor_argument(kwargs: dict[str, Any], exc: type[Exception], needle: str) -> None:
    with pytest.raises(exc, match=needle):
        VoxelMap(**kwargs)


@pytest.mark.parametrize(("name", "call", "exc", "needle"), MODULE_ROWS, ids=[r[0] for r in MODULE_ROWS])
def test_bad_module_function_argument(name: str, call: Callable[[], Any], exc: type[Exception], needle: str) -> None:
    with pytest.raises(exc, match=needle):
        call()


def test_numpy_integers_are_accepted() -> None:
    vm = _map()
    t, valid = vm.sample_rays(**{**_rays(), "n_stratified": np.int64(4)}, seed=np.uint64(2**63))
    assert t.shape == (2, 6) and valid.shape == (2, 6)
    assert vm.integrate_frame(**{**_frame(), "frame_index": np.int32(3)})["votes"] > 0
    leaf = int(vm.leaf_of_points(np.array([[0.01, 0.01, 1.0]], F32))[0])  # the point of pixel (u, v) = (2, 1.5)
    assert vm.queue(leaf, 0)[2].tolist() == [3]  # the numpy frame index is stored


@pytest.mark.parametrize("scale", [3e38, 1e-30])
def test_finite_features_of_any_magnitude_normalise(scale: float) -> None:
    """3e38 overflows |f|^2 in float32 and 1e-30 underflows it: both are finite, non-zero features."""
    rng = np.random.default_rng(0)
    unit = rng.normal(size=(1, D))
    unit /= np.linalg.norm(unit)
    big = (unit * scale).astype(F32)
    a, b = _map(), _map()
    a.integrate_frame(**{**_frame(), "mask_features": big})
    b.integrate_frame(**{**_frame(), "mask_features": unit.astype(F32)})
    np.testing.assert_allclose(a.fused_features()[1], b.fused_features()[1], atol=1e-6)
    # the text side of the queries too
    np.testing.assert_allclose(a.text_scores(big)[1], b.text_scores(unit.astype(F32))[1], atol=1e-6)
    a.observe_instances(big, *_instances()[1:], 0)
    ids, scores, *_ = a.query_instances(big, 1)
    assert ids[0, 0] == 0 and abs(scores[0, 0] - 1.0) < 1e-6
