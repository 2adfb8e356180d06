"""Compact keyframes (uint16 coordinates and depth, uint8 colors) against the full-precision float keyframes.

Tolerances: pixel coordinates and uint8 colors decode exactly; depth to half its quantisation step (``max depth /
65535 / 2``: 0.06 mm at 8 m); float colors (float16) to 5e-4. Training on compact keyframes renders the depth of
training on float ones to within 1 mm (the median over the view).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from o2vmap import _core
from o2vmap.field import FieldConfig, FieldTrainer
from o2vmap.field.trainer import _CompactKeyframe, _Keyframe

W, H = 40, 30
K = np.array([[30.0, 0, 20], [0, 30, 15], [0, 0, 1]])


def _frame(x: float, holes: bool = False, float_rgb: bool = False) -> SimpleNamespace:
    pose = np.eye(4)
    pose[0, 3] = x
    vv, uu = np.mgrid[0:H, 0:W]
    wx = x + (uu - 20) / 30
    rgb = np.stack([0.5 + 0.4 * np.sin(8 * wx), 0.5 + 0.4 * np.cos(6 * (vv - 15) / 30), np.full_like(wx, 0.3)], -1)
    depth = (1.0 + 0.3 * np.sin(3 * wx) + 0.05 * vv / H).astype(np.float32)  # not on the quantisation grid
    if holes:
        depth[5:12, 8:20] = 0.0
    colors = rgb.astype(np.float32) if float_rgb else (rgb * 255).astype(np.uint8)
    return SimpleNamespace(rgb=colors, depth=depth, pose=pose, K=K)


def _trainer(**optim: object) -> FieldTrainer:
    cfg = FieldConfig(seed=3)
    cfg.sampling.num_rays = 128
    cfg.sampling.hole_rays = True
    for key, value in optim.items():
        setattr(cfg.optim, key, value)
    return FieldTrainer(_core.VoxelMap(voxel_size=0.16), cfg)


def _full(trainer: FieldTrainer, frame: SimpleNamespace) -> _Keyframe:
    return trainer._prepare(frame.rgb, frame.depth, frame.pose, frame.K)


@pytest.mark.parametrize("holes", [False, True])
def test_compact_pixels_decode_to_the_float_pixels_within_tolerance(holes: bool) -> None:
    trainer = _trainer()
    full = _full(trainer, _frame(0.1, holes=holes))
    compact = _CompactKeyframe.from_frame(full)
    assert compact.count == full.count and compact.measured == full.measured
    assert (compact.measured is not None) == holes
    assert compact.nbytes == 9 * full.count  # 2 + 2 + 2 + 3 bytes a pixel (a float keyframe: 24)
    idx = np.random.default_rng(0).integers(0, full.count, size=4000)
    cu, cv, cd, ct, cc = compact.pixels(idx)
    fu, fv, fd, ft, fc = full.pixels(idx)
    for got in (cu, cv, cd, ct, cc):
        assert got.dtype == np.float32
    assert np.array_equal(cu, fu) and np.array_equal(cv, fv) and np.array_equal(cc, fc)
    half_step = compact.depth_step / 2
    assert half_step <= 8.0 / 65535 / 2 + 1e-12
    assert np.abs(cd - fd).max() <= half_step * (1 + 1e-5)
    assert np.array_equal(np.isnan(ct), np.isnan(ft))  # the same hole pixels have no depth target
    measured = ~np.isnan(ft)
    assert np.abs(ct[measured] - ft[measured]).max() <= half_step * (1 + 1e-5)
    if holes:
        assert np.isnan(ft).any()


def test_float_colors_are_kept_as_float16() -> None:
    trainer = _trainer()
    full = _full(trainer, _frame(0.0, float_rgb=True))
    compact = _CompactKeyframe.from_frame(full)
    assert compact.rgb.dtype == np.float16
    idx = np.arange(full.count)
    assert np.abs(compact.pixels(idx)[4] - full.pixels(idx)[4]).max() <= 5e-4


def test_the_window_batches_of_compact_and_float_keyframes_agree() -> None:
    compact = _trainer(keyframe_every=1, keyframe_pixels=None)
    frames = [_frame(0.03 * i, holes=i % 2 == 1) for i in range(4)]
    for frame in frames:
        compact.step(frame, iterations=1)
    assert all(isinstance(kf, _CompactKeyframe) for kf in compact.keyframes)
    float_trainer = _trainer(keyframe_every=1, keyframe_pixels=None)
    float_trainer.keyframes = [_full(float_trainer, f) for f in frames]  # what the window held before
    current = _full(compact, _frame(0.2))
    a = compact._batch(current, np.random.default_rng(7))
    b = float_trainer._batch(current, np.random.default_rng(7))
    origins, dirs, depth, target, color = (np.asarray(x) for x in a)
    assert np.array_equal(origins, b[0]) and np.array_equal(dirs, b[1]) and np.array_equal(color, b[4])
    assert np.abs(depth - b[2]).max() <= 8.0 / 65535 / 2
    assert np.array_equal(np.isnan(target), np.isnan(b[3]))
    assert np.nanmax(np.abs(target - b[3])) <= 8.0 / 65535 / 2


def test_training_on_compact_keyframes_renders_the_depth_of_float_keyframes() -> None:
    torch.set_num_threads(1)

    def train(compact: bool) -> np.ndarray:
        trainer = _trainer(keyframe_every=2, keyframe_pixels=None)
        if not compact:
            trainer._keep = lambda kf, index: kf  # type: ignore[method-assign]  # keep the float keyframe
        for i in range(8):
            trainer.step(_frame(0.02 * i), iterations=20 if i == 0 else 4)
        assert isinstance(trainer.keyframes[0], _CompactKeyframe) == compact
        return trainer.render(_frame(0.07).pose, K, W, H).depth

    with_compact, with_float = train(True), train(False)
    assert np.median(np.abs(with_compact - with_float)) < 1e-3, np.median(np.abs(with_compact - with_float))


def test_keyframe_pixels_keeps_a_seeded_subset_measured_pixels_first() -> None:
    trainer = _trainer(keyframe_pixels=300)
    frame = _frame(0.0, holes=True)
    full = _full(trainer, frame)
    a, b = trainer._keep(full, 4), trainer._keep(full, 4)
    assert a.count == 300 and np.array_equal(a.u, b.u) and np.array_equal(a.v, b.v)
    assert not np.array_equal(trainer._keep(full, 5).u, a.u)  # another frame index draws other pixels
    keys = set(zip(full.u.astype(int).tolist(), full.v.astype(int).tolist(), strict=True))
    assert set(zip(a.u.astype(int).tolist(), a.v.astype(int).tolist(), strict=True)) <= keys
    # the kept measured pixels come first: the depth target is NaN exactly past a.measured
    target = a.depth_target(np.arange(a.count))
    assert a.measured is not None and 0 < a.measured < a.count
    assert not np.isnan(target[: a.measured]).any() and np.isnan(target[a.measured :]).all()
    holes = frame.depth[a.v.astype(int), a.u.astype(int)] == 0
    assert np.array_equal(holes, np.arange(a.count) >= a.measured)


def test_compact_keyframes_survive_a_state_dict_round_trip() -> None:
    trainer = _trainer(keyframe_every=1, keyframe_pixels=500)
    for i in range(3):
        trainer.step(_frame(0.03 * i, holes=True), iterations=1)
    state = trainer.state_dict()
    assert state["keyframes"][0]["depth"].dtype == torch.uint16 and state["keyframes"][0]["rgb"].dtype == torch.uint8
    again = _trainer(keyframe_every=1, keyframe_pixels=500)
    again.load_state_dict(state)
    assert again.keyframe_bytes() == trainer.keyframe_bytes() == 3 * 500 * 9
    for mine, theirs in zip(trainer.keyframes, again.keyframes, strict=True):
        idx = np.arange(mine.count)
        for x, y in zip(mine.pixels(idx), theirs.pixels(idx), strict=True):
            np.testing.assert_array_equal(x, y)
        assert mine.measured == theirs.measured
