"""Frame admission is all or nothing: the bad-input catalogue of ``Mapper.add_frame`` (issue 17, section 1).

Each row of :data:`BAD_FRAMES` is a frame a user could hand the mapper (built, then a field replaced, as a user's
code may do), with the error type and a message fragment it must give. After each refused frame the map is
unchanged (base voxels, leaves, instances, frames, semantic frames, the field's frames and steps), nothing is queued
for perception, and the next good frame is accepted. Hypothesis strategies generate valid and corrupted frames.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mapper_fakes import TableEmbedder
from o2vmap.config import MapperConfig
from o2vmap.datasets import Frame, Intrinsics
from o2vmap.mapper import Mapper
from o2vmap.perception.gt import GroundTruthSegmenter

torch.set_num_threads(1)

W, H = 32, 24
K = Intrinsics(W, H, 30.0, 30.0, (W - 1) / 2, (H - 1) / 2)


def _pose(tx: float) -> np.ndarray:
    pose = np.eye(4)
    pose[0, 3] = tx
    return pose


def _frame(index: int, tx: float = 0.0) -> Frame:
    """A camera looking down +z at a wall 1 m away; left half instance 1, right half instance 2."""
    instances = np.ones((H, W), np.int32)
    instances[:, W // 2 :] = 2
    rgb = np.full((H, W, 3), 80, np.uint8)
    return Frame(rgb, np.full((H, W), 1.0, np.float32), _pose(tx), K, index, float(index), instances)


def _config(name: str) -> MapperConfig:
    """``no-field``: perception on every frame, no field; ``field``: a tiny field and perception on every frame;
    ``field-nonsemantic``: a tiny field and perception on every other frame (the refused frame is not semantic)."""
    config = MapperConfig(semantic_every=2 if name == "field-nonsemantic" else 1)
    config.field.enabled = name != "no-field"
    config.field.optim.first_frame_iters = 1
    config.field.optim.iters_per_frame = 1
    config.field.sampling.num_rays = 64
    config.perception.min_mask_area = 0.0
    config.perception.instance_point_stride = 2
    config.core.instance_min_points = 5
    return config


def _mapper(name: str) -> Mapper:
    return Mapper(_config(name), segmenter=GroundTruthSegmenter(), embedder=TableEmbedder(["wall", "door", "x", "y"]))


def _state(mapper: Mapper) -> dict[str, Any]:
    trainer = mapper.trainer
    return {
        "base_voxels": int(mapper.map.num_base_voxels),
        "leaves": int(mapper.map.num_leaves),
        "instances": int(mapper.map.num_instances),
        "frames_added": mapper.frames_added,
        "semantic_frames": mapper.semantic_frames,
        "field_frames": None if trainer is None else trainer.frames_seen,
        "field_steps": None if trainer is None else trainer.total_iterations,
    }


def _replace(**fields: Any) -> Callable[[Frame], Frame]:
    """A row's frame: a good frame with fields replaced after construction (Frame checks only on construction)."""

    def make(good: Frame) -> Frame:
        bad = copy.copy(good)
        for name, value in fields.items():
            setattr(bad, name, value(good) if callable(value) else value)
        return bad

    return make


def _scaled_pose(good: Frame) -> np.ndarray:
    pose = good.pose.copy()
    pose[:3, :3] *= 3.0
    return pose


def _sheared_pose(good: Frame) -> np.ndarray:
    pose = good.pose.copy()
    pose[:3, :3] = pose[:3, :3] @ np.array([[1.0, 0.4, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    return pose


def _tampered_intrinsics(**values: float) -> Callable[[Frame], Intrinsics]:
    """Intrinsics altered in place after construction (a frozen dataclass can still be bypassed)."""

    def make(good: Frame) -> Intrinsics:
        k = copy.copy(good.intrinsics)
        for name, value in values.items():
            object.__setattr__(k, name, value)
        return k

    return make


@dataclass(frozen=True)
class Row:
    """One bad frame and the error it must give."""

    name: str
    make: Callable[[Frame], Frame]
    error: type[Exception]
    fragment: str


BAD_FRAMES = [
    Row("nan-pose", _replace(pose=np.full((4, 4), np.nan)), ValueError, "Frame.pose (frame 1): expected finite"),
    Row(
        "inf-translation", _replace(pose=lambda f: f.pose + np.pad([[np.inf]], ((0, 3), (3, 0)))), ValueError, "finite"
    ),
    Row("pose-scaled-x3", _replace(pose=_scaled_pose), ValueError, "Frame.pose (frame 1): not a rigid transform"),
    Row("pose-sheared", _replace(pose=_sheared_pose), ValueError, "Frame.pose (frame 1): not a rigid transform"),
    Row("pose-mirrored-det-1", _replace(pose=np.diag([1.0, 1.0, -1.0, 1.0])), ValueError, "determinant -1"),
    Row("pose-bottom-row", _replace(pose=lambda f: f.pose + np.pad([[0.5]], ((3, 0), (0, 3)))), ValueError, "last row"),
    Row("pose-3x3", _replace(pose=np.eye(3)), ValueError, "Frame.pose (frame 1): expected a 4x4"),
    Row("focal-1e-30", _replace(intrinsics=_tampered_intrinsics(fx=1e-30, fy=1e-30)), ValueError, "fx = 1e-30"),
    Row("focal-negative", _replace(intrinsics=_tampered_intrinsics(fy=-30.0)), ValueError, "Frame.intrinsics"),
    Row("principal-point-far", _replace(intrinsics=_tampered_intrinsics(cx=1e6)), ValueError, "cx = 1e+06"),
    Row("intrinsics-matrix", _replace(intrinsics=K.matrix()), TypeError, "Frame.intrinsics (frame 1)"),
    Row(
        "depth-uint16-millimetres",
        _replace(depth=lambda f: (f.depth * 1000).astype(np.uint16)),
        ValueError,
        "Frame.depth (frame 1): expected float32",
    ),
    Row("depth-float64", _replace(depth=lambda f: f.depth.astype(np.float64)), ValueError, "Frame.depth (frame 1)"),
    Row("depth-other-size", _replace(depth=np.ones((H, W + 1), np.float32)), ValueError, "Frame.depth (frame 1)"),
    Row("depth-3d", _replace(depth=np.ones((H, W, 1), np.float32)), ValueError, "Frame.depth (frame 1)"),
    Row("depth-list", _replace(depth=lambda f: f.depth.tolist()), TypeError, "Frame.depth (frame 1)"),
    Row("rgb-other-size", _replace(rgb=np.zeros((H // 2, W // 2, 3), np.uint8)), ValueError, "Frame.rgb (frame 1)"),
    Row("rgb-float", _replace(rgb=lambda f: f.rgb / 255.0), ValueError, "Frame.rgb (frame 1): expected uint8"),
    Row("rgb-gray", _replace(rgb=np.zeros((H, W), np.uint8)), ValueError, "Frame.rgb (frame 1)"),
    Row("rgb-none", _replace(rgb=None), TypeError, "Frame.rgb (frame 1)"),
    Row("instances-other-size", _replace(instances=np.ones((H, W + 2), np.int32)), ValueError, "Frame.instances"),
    Row("instances-float", _replace(instances=np.ones((H, W), np.float32)), ValueError, "Frame.instances"),
    Row(
        "empty-frame",
        _replace(
            rgb=np.zeros((0, 0, 3), np.uint8),
            depth=np.zeros((0, 0), np.float32),
            instances=np.zeros((0, 0), np.int32),
            intrinsics=_tampered_intrinsics(width=0, height=0),
        ),
        ValueError,
        "Frame.intrinsics (frame 1): width",
    ),
    Row("index-negative", _replace(index=-1), ValueError, "Frame.index"),
    Row("index-too-large", _replace(index=2**40), ValueError, "Frame.index"),
    Row("index-text", _replace(index="1"), ValueError, "Frame.index"),
    Row("timestamp-nan", _replace(timestamp=float("nan")), ValueError, "Frame.timestamp (frame 1)"),
]
"""The catalogue: every finding of issue 17 section 1 is a row (NaN pose on a semantic frame, non-rigid poses,
1e-30 px focal), with the other ways a frame can be malformed."""


NO_GROUND_TRUTH = Row("no-ground-truth", _replace(instances=None), ValueError, "Frame.instances (frame 1)")
"""A semantic frame without the ground truth the ``gt`` segmenter needs."""


CONFIGS = ("no-field", "field", "field-nonsemantic")


@pytest.mark.parametrize("config", CONFIGS)
@pytest.mark.parametrize("row", BAD_FRAMES, ids=lambda row: row.name)
def test_a_refused_frame_changes_nothing(config: str, row: Row) -> None:
    mapper = _mapper(config)
    mapper.add_frame(_frame(0))
    before = _state(mapper)
    assert before["base_voxels"] > 0 and before["instances"] > 0 and before["frames_added"] == 1
    with pytest.raises(row.error) as error:
        mapper.add_frame(row.make(_frame(1, tx=0.3)))
    assert row.fragment in str(error.value), str(error.value)
    assert _state(mapper) == before
    assert mapper.flush()["integrated"] == []  # nothing was queued for perception
    assert _state(mapper) == before
    # the next good frame is accepted, and so is the flush after it (no earlier frame's error comes back)
    stats = mapper.add_frame(_frame(2, tx=0.3))
    mapper.flush()
    after = _state(mapper)
    assert stats["frame"] == 2 and after["frames_added"] == 2
    assert after["base_voxels"] >= before["base_voxels"]
    if config != "field-nonsemantic":
        assert after["semantic_frames"] == 2


@pytest.mark.parametrize("row", BAD_FRAMES, ids=lambda row: row.name)
def test_frames_are_checked_by_the_same_rule_on_construction(row: Row) -> None:
    fields = vars(row.make(_frame(1)))
    with pytest.raises(row.error) as error:
        Frame(**fields)
    assert row.fragment in str(error.value), str(error.value)


@pytest.mark.parametrize("config", ["no-field", "field"])
def test_a_semantic_frame_without_its_ground_truth_changes_nothing(config: str) -> None:
    mapper = _mapper(config)
    mapper.add_frame(_frame(0))
    before = _state(mapper)
    with pytest.raises(NO_GROUND_TRUTH.error) as error:
        mapper.add_frame(NO_GROUND_TRUTH.make(_frame(1)))
    assert NO_GROUND_TRUTH.fragment in str(error.value)
    assert _state(mapper) == before and mapper.flush()["integrated"] == []
    mapper.add_frame(_frame(2))
    assert mapper.frames_added == 2


def test_a_non_rigid_pose_does_not_grow_the_map() -> None:
    # issue 17: a x3 pose on a non-semantic frame of a field run grew the map (375 -> 1960 base voxels there)
    mapper = _mapper("field-nonsemantic")
    mapper.add_frame(_frame(0))
    base = mapper.map.num_base_voxels
    for make in (_scaled_pose, _sheared_pose):
        frame = _frame(1)
        frame.pose = make(frame)
        with pytest.raises(ValueError, match="not a rigid transform"):
            mapper.add_frame(frame)
    assert mapper.map.num_base_voxels == base


def test_a_frame_without_depth_in_range_is_a_frame_without_measurements() -> None:
    # not an error (a sensor may see nothing in range): the frame counts, the field is not stepped, nothing is
    # allocated, and nothing is left half-admitted (the field used to raise "no valid depth pixel" after queueing)
    for depth in (0.0, np.nan, -1.0, 50.0):
        mapper = _mapper("field")
        mapper.add_frame(_frame(0))
        before = _state(mapper)
        frame = _frame(1)
        frame.depth = np.full((H, W), depth, np.float32)
        mapper.add_frame(frame)
        mapper.flush()
        after = _state(mapper)
        assert after["frames_added"] == 2 and after["field_frames"] == before["field_frames"]
        assert after["base_voxels"] == before["base_voxels"] and after["instances"] == before["instances"]
        mapper.add_frame(_frame(2))
        assert mapper.frames_added == 3


@pytest.mark.parametrize("background", [False, True])
def test_a_failing_field_step_drops_the_frames_perception(background: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    # a failure the checks cannot see (here: injected): nothing stays queued, frames_added is unchanged, the error
    # says what the step had changed, and neither the next frame nor flush raises the failed frame's error
    mapper = _mapper("field")
    mapper.config.perception.background = background
    mapper.add_frame(_frame(0))
    before = _state(mapper)
    real_step = mapper.trainer.step

    def failing_step(frame: Frame) -> Any:
        mapper.map.allocate_points(np.array([[5.0, 5.0, 5.0]], np.float32))  # changes the map, then fails
        raise RuntimeError("injected field failure")

    monkeypatch.setattr(mapper.trainer, "step", failing_step)
    with pytest.raises(RuntimeError, match="injected") as error:
        mapper.add_frame(_frame(1, tx=0.3))
    notes = " ".join(getattr(error.value, "__notes__", []))
    if hasattr(error.value, "add_note"):
        assert "frame 1 was not admitted" in notes and "allocated 1 base voxels" in notes
    assert mapper.frames_added == before["frames_added"] and mapper.semantic_frames == before["semantic_frames"]
    assert mapper.flush()["integrated"] == []
    monkeypatch.setattr(mapper.trainer, "step", real_step)
    stats = mapper.add_frame(_frame(2, tx=0.3))
    flushed = mapper.flush()
    assert 2 in stats["integrated"] + flushed["integrated"]
    assert mapper.frames_added == 2 and mapper.semantic_frames == 2
    mapper.close()


def test_queries_at_a_bad_view_are_refused() -> None:
    mapper = _mapper("no-field")
    mapper.add_frame(_frame(0))
    good = _frame(1)
    for pose, fragment in [
        (_scaled_pose(good), "pose: not a rigid transform"),
        (_sheared_pose(good), "pose: not a rigid transform"),
        (np.diag([1.0, -1.0, 1.0, 1.0]), "determinant"),
        (np.full((4, 4), np.nan), "pose: expected finite"),
    ]:
        with pytest.raises(ValueError, match=fragment):
            mapper.segment("wall", pose, good.intrinsics)
        with pytest.raises(ValueError, match=fragment):
            mapper.render_relevance("wall", pose, good.intrinsics, depth=good.depth)
    with pytest.raises(ValueError, match="fx = 1e-30"):
        mapper.segment("wall", good.pose, np.diag([1e-30, 1e-30, 1.0]), size=(W, H))
    with pytest.raises(ValueError, match="fx = 1e-30"):
        mapper.render_relevance("wall", good.pose, _tampered_intrinsics(fx=1e-30)(good))
    assert mapper.segment("wall", good.pose, good.intrinsics).shape == (H, W)


# ---------------------------------------------------------------------------------------------- hypothesis


@st.composite
def rigid_poses(draw: st.DrawFn) -> np.ndarray:
    """A camera-to-world pose a few meters from the origin, rotation from a random unit quaternion."""
    q = np.array(draw(st.tuples(*[st.floats(-1.0, 1.0)] * 4)), np.float64)
    if np.linalg.norm(q) < 0.1:
        q = np.array([1.0, 0.0, 0.0, 0.0])
    w, x, y, z = q / np.linalg.norm(q)
    pose = np.eye(4)
    pose[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    pose[:3, 3] = draw(st.tuples(*[st.floats(-3.0, 3.0)] * 3))
    return pose


@st.composite
def frames(draw: st.DrawFn, index: int = 0) -> Frame:
    """Valid frames of a small random size: sane intrinsics, a rigid pose, depth with holes (0, NaN, inf, < 0)."""
    h, w = draw(st.integers(4, 12)), draw(st.integers(4, 12))
    f = draw(st.floats(0.5, 3.0)) * max(w, h)
    k = Intrinsics(w, h, f, f * draw(st.floats(0.9, 1.1)), (w - 1) / 2, (h - 1) / 2)
    seed = draw(st.integers(0, 2**31))
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.3, 6.0, (h, w)).astype(np.float32)
    holes = rng.random((h, w)) < draw(st.floats(0.0, 0.5))
    depth[holes] = rng.choice(np.array([0.0, np.nan, np.inf, -1.0], np.float32), size=int(holes.sum()))
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    instances = rng.integers(0, 4, (h, w)).astype(np.int32)
    return Frame(rgb, depth, draw(rigid_poses()), k, index, float(index), instances)


CORRUPTIONS: dict[str, Callable[[Frame, np.random.Generator], None]] = {
    "pose-nan": lambda f, r: f.pose.__setitem__((r.integers(4), r.integers(4)), np.nan),
    "pose-scaled": lambda f, r: f.pose[:3, :3].__imul__(r.choice([0.5, 1.2, 3.0])),
    "pose-sheared": lambda f, r: f.pose.__setitem__((0, 1), f.pose[0, 1] + r.choice([-0.3, 0.2, 0.5])),
    "pose-mirrored": lambda f, r: f.pose[:3, r.integers(3)].__imul__(-1.0),
    "pose-bottom-row": lambda f, r: f.pose.__setitem__((3, r.integers(3)), 0.25),
    "focal": lambda f, r: object.__setattr__(f.intrinsics, "fx", float(r.choice([1e-30, -1.0, 1e9, np.nan]))),
    "depth-dtype": lambda f, r: setattr(
        f, "depth", np.nan_to_num(f.depth, posinf=0).astype(r.choice([np.float64, np.uint16]))
    ),
    "depth-size": lambda f, r: setattr(f, "depth", np.ones((f.height + 1, f.width), np.float32)),
    "rgb-size": lambda f, r: setattr(f, "rgb", np.zeros((f.height, f.width + 1, 3), np.uint8)),
    "instances-size": lambda f, r: setattr(f, "instances", np.zeros((f.height, f.width + 3), np.int32)),
}


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(first=frames(index=0), second=frames(index=1))
def test_valid_frames_are_always_admitted(first: Frame, second: Frame) -> None:
    mapper = _mapper("no-field")
    mapper.add_frame(first)
    mapper.add_frame(second)
    mapper.flush()
    assert mapper.frames_added == 2 and mapper.semantic_frames == 2


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    good=frames(index=0),
    bad=frames(index=1),
    corruption=st.sampled_from(sorted(CORRUPTIONS)),
    seed=st.integers(0, 2**31),
)
def test_corrupted_frames_are_refused_and_change_nothing(good: Frame, bad: Frame, corruption: str, seed: int) -> None:
    bad.intrinsics = copy.copy(bad.intrinsics)  # corrupted in place below
    CORRUPTIONS[corruption](bad, np.random.default_rng(seed))
    mapper = _mapper("no-field")
    mapper.add_frame(good)
    before = _state(mapper)
    with pytest.raises((ValueError, TypeError), match=r"Frame\.\w+ \(frame 1\)"):
        mapper.add_frame(bad)
    assert _state(mapper) == before and mapper.flush()["integrated"] == []
    mapper.add_frame(good)
    assert mapper.frames_added == 2
