from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from o2vmap import _core
from o2vmap.field import FieldConfig, FieldTrainer

W, H = 40, 30
K = np.array([[30.0, 0, 20], [0, 30, 15], [0, 0, 1]])
PLANE_Z = 1.0


def _frame(x: float) -> SimpleNamespace:
    pose = np.eye(4)
    pose[0, 3] = x
    vv, uu = np.mgrid[0:H, 0:W]
    wx = x + (uu - 20) / 30 * PLANE_Z
    rgb = np.stack([0.5 + 0.4 * np.sin(8 * wx), 0.5 + 0.4 * np.cos(6 * (vv - 15) / 30), np.full_like(wx, 0.3)], -1)
    return SimpleNamespace(rgb=(rgb * 255).astype(np.uint8), depth=np.full((H, W), PLANE_Z, np.float32), pose=pose, K=K)


@pytest.fixture(scope="module")
def plane_trainer() -> FieldTrainer:
    torch.set_num_threads(1)
    _core.set_num_threads(1)
    cfg = FieldConfig(seed=0)
    cfg.sampling.num_rays = 256
    cfg.optim.first_frame_iters = 80
    trainer = FieldTrainer(_core.VoxelMap(voxel_size=0.16), cfg)
    for i in range(12):
        trainer.step(_frame(0.02 * i), iterations=None if i == 0 else 8)
    return trainer


def test_trained_plane_renders_its_depth(plane_trainer):
    view = plane_trainer.render(_frame(0.1).pose, K, W, H)
    assert view.depth.shape == (H, W) and view.color.shape == (H, W, 3) and view.accumulation.shape == (H, W)
    err = np.abs(view.depth - PLANE_Z)
    assert np.median(err) < 0.02, f"median depth error {np.median(err):.4f} m"
    assert np.median(view.accumulation) > 0.95
    k = plane_trainer.config.render.keep_samples
    assert view.sample_points.shape == (H, W, k, 3) and view.sample_weights.shape == (H, W, k)
    # the kept samples are the ones near the surface
    near = np.abs(view.sample_t - PLANE_Z) < 0.1
    assert (view.sample_weights * near).sum() > 0.9 * view.sample_weights.sum()
    psnr = -10 * np.log10(((view.color - _frame(0.1).rgb / 255.0) ** 2).mean())
    assert psnr > 18


def test_trainer_keyframes_and_stats(plane_trainer):
    assert plane_trainer.frames_seen == 12
    assert len(plane_trainer.keyframes) == 3  # frames 0, 5, 10
    assert plane_trainer.field.tables.capacity >= plane_trainer.voxel_map.num_corners


def test_trainer_is_deterministic():
    def run() -> np.ndarray:
        cfg = FieldConfig(seed=5)
        cfg.sampling.num_rays = 64
        tr = FieldTrainer(_core.VoxelMap(voxel_size=0.16), cfg)
        tr.step(_frame(0.0), iterations=3)
        tr.step(_frame(0.05), iterations=2)
        return tr.field.tables.geometry.detach().numpy().copy()

    np.testing.assert_array_equal(run(), run())


def test_bad_inputs_raise_naming_the_argument():
    tr = FieldTrainer(_core.VoxelMap(voxel_size=0.16), FieldConfig())
    f = _frame(0.0)
    with pytest.raises(ValueError, match="rgb"):
        tr.step(rgb=f.rgb[:, :, :2], depth=f.depth, pose=f.pose, K=K)
    with pytest.raises(ValueError, match="depth"):
        tr.step(rgb=f.rgb, depth=f.depth[0], pose=f.pose, K=K)
    bad_pose = f.pose.copy()
    bad_pose[1, 3] = np.nan
    with pytest.raises(ValueError, match="pose"):
        tr.step(rgb=f.rgb, depth=f.depth, pose=bad_pose, K=K)
    with pytest.raises(ValueError, match="pose"):
        tr.step(rgb=f.rgb, depth=f.depth, pose=np.eye(3), K=K)
    with pytest.raises(ValueError, match="K"):
        tr.step(rgb=f.rgb, depth=f.depth, pose=f.pose, K=np.eye(2))
    with pytest.raises(ValueError, match="empty frame"):
        tr.step(rgb=f.rgb, depth=np.zeros_like(f.depth), pose=f.pose, K=K)
    with pytest.raises(ValueError, match="depth"):
        tr.step(rgb=np.zeros((0, 0, 3), np.uint8), depth=np.zeros((0, 0), np.float32), pose=f.pose, K=K)
    with pytest.raises(ValueError, match="rgb"):
        tr.step(SimpleNamespace(rgb=None, depth=f.depth, pose=f.pose, K=K))
    with pytest.raises(ValueError, match="width"):
        tr.render(f.pose, K, 0, 10)
    assert tr.frames_seen == 0


def test_frame_with_intrinsics_object_is_accepted():
    f = _frame(0.0)
    intr = SimpleNamespace(fx=30.0, fy=30.0, cx=20.0, cy=15.0, width=W, height=H)
    tr = FieldTrainer(_core.VoxelMap(voxel_size=0.16), FieldConfig())
    stats = tr.step(SimpleNamespace(rgb=f.rgb, depth=f.depth, pose=f.pose, intrinsics=intr), iterations=1)
    assert stats.iterations == 1 and stats.new_voxels > 0 and stats.keyframe


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_trainer_runs_on_cuda():
    cfg = FieldConfig(device="cuda")
    cfg.sampling.num_rays = 128
    tr = FieldTrainer(_core.VoxelMap(voxel_size=0.16), cfg)
    stats = tr.step(_frame(0.0), iterations=3)
    assert np.isfinite(stats.loss) and tr.field.tables.geometry.is_cuda
    view = tr.render(_frame(0.0).pose, K, W, H)
    assert view.depth.shape == (H, W)


def test_datasets_frame_is_accepted():
    from o2vmap.datasets.frame import Frame
    from o2vmap.geometry import Intrinsics

    f = _frame(0.0)
    frame = Frame(
        rgb=f.rgb,
        depth=f.depth,
        pose=f.pose,
        intrinsics=Intrinsics(width=W, height=H, fx=30.0, fy=30.0, cx=20.0, cy=15.0),
        index=0,
        timestamp=0.0,
    )
    tr = FieldTrainer(_core.VoxelMap(voxel_size=0.16), FieldConfig())
    assert tr.step(frame, iterations=1).new_voxels > 0


def test_render_normalisation_divides_by_accumulation(plane_trainer):
    import copy

    from o2vmap.field.rendering import render

    pose = _frame(0.1).pose
    raw_cfg = copy.deepcopy(plane_trainer.config)
    raw_cfg.render.normalize = False
    raw = render(plane_trainer.field, pose, K, W, H, raw_cfg)
    norm = plane_trainer.render(pose, K, W, H)
    hit = raw.accumulation > plane_trainer.config.render.min_accumulation
    np.testing.assert_allclose(norm.depth[hit], raw.depth[hit] / raw.accumulation[hit], rtol=1e-5)
    np.testing.assert_allclose(norm.color[hit], raw.color[hit] / raw.accumulation[hit, None], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(norm.depth[~hit], raw.depth[~hit])
    np.testing.assert_array_equal(norm.accumulation, raw.accumulation)


@pytest.mark.parametrize(("row_adam", "color_uses_geometry"), [(False, True), (True, False)])
def test_trainer_variants_fit_the_plane(row_adam, color_uses_geometry):
    cfg = FieldConfig(seed=1)
    cfg.sampling.num_rays = 128
    cfg.optim.row_adam = row_adam
    cfg.decoder.color_uses_geometry = color_uses_geometry
    tr = FieldTrainer(_core.VoxelMap(voxel_size=0.16), cfg)
    assert (tr.table_optimizer is not None) == row_adam
    first = tr.step(_frame(0.0), iterations=40)
    for i in range(1, 4):
        tr.step(_frame(0.02 * i), iterations=8)
    assert first.depth_loss < 0.01
    view = tr.render(_frame(0.03).pose, K, W // 2, H // 2)
    assert np.median(np.abs(view.depth - PLANE_Z)) < 0.1


def test_background_fills_pixels_the_field_does_not_cover(plane_trainer):
    from o2vmap.field.rendering import render

    # a camera looking away from the plane (rotated 180 degrees about y): no allocated voxel in view
    pose = np.diag([-1.0, 1.0, -1.0, 1.0])
    mean = np.concatenate([_frame(0.02 * i).rgb.reshape(-1, 3) / 255.0 for i in range(12)]).mean(0)
    np.testing.assert_allclose(plane_trainer.background_color, mean, atol=1e-5)
    view = plane_trainer.render(pose, K, W, H)
    assert view.accumulation.max() == 0.0
    np.testing.assert_allclose(view.color, np.broadcast_to(mean, view.color.shape), atol=1e-5)
    black = render(plane_trainer.field, pose, K, W, H, background=None)
    assert black.color.max() == 0.0
    # pixels on the plane (A ~ 1, normalised) are not changed by the background
    on = plane_trainer.render(_frame(0.1).pose, K, W, H)
    off = render(plane_trainer.field, _frame(0.1).pose, K, W, H)
    hit = on.accumulation > plane_trainer.config.render.min_accumulation
    assert hit.mean() > 0.9
    np.testing.assert_allclose(on.color[hit], off.color[hit], atol=1e-6)
    with pytest.raises(ValueError, match="background: expected 3 finite RGB values"):
        render(plane_trainer.field, pose, K, W, H, background=[0.5, np.nan, 0.5])


def _holed(frame: SimpleNamespace) -> SimpleNamespace:
    """The plane frame with no depth in a block (as on a black counter top)."""
    depth = frame.depth.copy()
    depth[8:20, 12:30] = 0.0
    return SimpleNamespace(rgb=frame.rgb, depth=depth, pose=frame.pose, K=frame.K)


def test_hole_pixels_are_drawn_for_the_color_term_only():
    frame = _holed(_frame(0.0))
    n_valid = int((frame.depth > 0).sum())
    cfg = FieldConfig(seed=2)
    cfg.sampling.num_rays = 2000
    tr = FieldTrainer(_core.VoxelMap(voxel_size=0.16), cfg)
    kf = tr._prepare(frame.rgb, frame.depth, frame.pose, K)
    assert kf.measured == n_valid and kf.depth.shape[0] == H * W
    # the holes' depth is the inpainted plane: it places their samples, it is not a loss target
    np.testing.assert_allclose(kf.depth[n_valid:], PLANE_Z, rtol=1e-3)
    idx = np.arange(H * W)
    target = kf.depth_target(idx)
    assert np.isnan(target[n_valid:]).all()
    np.testing.assert_array_equal(target[:n_valid], kf.depth[:n_valid])
    np.testing.assert_array_equal(kf.rgb[n_valid:], frame.rgb[8:20, 12:30].reshape(-1, 3) / np.float32(255.0))
    _, _, guide, target, _ = tr._batch(kf, np.random.default_rng(0))
    assert np.isfinite(guide).all()
    share = np.isnan(target).mean()
    assert abs(share - (1 - n_valid / (H * W))) < 0.05, share
    # the background color is the mean of the measured pixels only
    tr.step(frame, iterations=1)
    assert tr.color_count == n_valid
    off = FieldConfig(seed=2)
    off.sampling.hole_rays = False
    plain = FieldTrainer(_core.VoxelMap(voxel_size=0.16), off)._prepare(frame.rgb, frame.depth, frame.pose, K)
    assert plain.measured is None and plain.depth.shape[0] == n_valid


def test_hole_rays_learn_the_color_where_depth_is_missing():
    # every frame misses depth in the same block: only hole rays teach the field the color seen there
    def fit(hole_rays: bool) -> float:
        cfg = FieldConfig(seed=3)
        cfg.sampling.num_rays = 128
        cfg.sampling.hole_rays = hole_rays
        cfg.color_grid.table_size = 2**10
        tr = FieldTrainer(_core.VoxelMap(voxel_size=0.16), cfg)
        for i in range(4):
            tr.step(_holed(_frame(0.02 * i)), iterations=40 if i == 0 else 8)
        truth = _frame(0.03)
        view = tr.render(truth.pose, K, W, H)
        err = (view.color - truth.rgb / 255.0)[8:20, 14:28]
        return float(-10 * np.log10((err**2).mean()))

    with_holes, without = fit(True), fit(False)
    assert with_holes > without + 5.0, (with_holes, without)  # measured: 37.5 vs 11.4 dB
