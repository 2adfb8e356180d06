"""Color-to-depth registration: against a plain per-pixel reference, on the 7-Scenes reader, and on real frames."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from o2vmap.datasets import Intrinsics, load
from o2vmap.datasets.registration import register_color
from o2vmap.datasets.sevenscenes import KINECT_RGB


def _pattern(k: Intrinsics) -> np.ndarray:
    """A smooth color pattern as a function of the ray direction, imaged by camera ``k`` (uint8)."""
    u, v = np.meshgrid(np.arange(k.width, dtype=np.float64), np.arange(k.height, dtype=np.float64))
    x, y = (u - k.cx) / k.fx, (v - k.cy) / k.fy
    img = np.stack([np.sin(3 * x) * 0.5 + 0.5, np.cos(4 * y) * 0.5 + 0.5, 0.5 + 0.4 * x * y], axis=-1)
    return np.clip(img * 255, 0, 255).round().astype(np.uint8)


def test_registration_matches_the_ray_reference() -> None:
    depth_k = Intrinsics(80, 60, 73.0, 73.0, 40.0, 30.0)
    color_k = Intrinsics(96, 72, 66.0, 65.0, 47.0, 36.5)
    out = register_color(_pattern(color_k), depth_k, color_k)
    assert out.shape == (60, 80, 3) and out.dtype == np.uint8
    # the reference: the same pattern imaged directly along the depth camera's rays
    expected = _pattern(depth_k).astype(np.int32)
    inner = np.s_[2:-2, 2:-2]
    err = np.abs(out.astype(np.int32) - expected)[inner]
    assert err.max() <= 3  # bilinear resampling of a smooth pattern: rounding-level error
    # unregistered, the same pixels differ a lot (the check can fail)
    naive = cv2.resize(_pattern(color_k), (80, 60)).astype(np.int32)
    assert np.abs(naive - expected)[inner].max() > 20


def test_registration_identity_and_bad_input() -> None:
    k = Intrinsics(16, 12, 20.0, 20.0, 8.0, 6.0)
    img = np.random.default_rng(0).integers(0, 256, (12, 16, 3), dtype=np.uint8)
    assert register_color(img, k, k) is img
    with pytest.raises(ValueError, match=r"rgb: expected an \(H, W, 3\) image"):
        register_color(img[..., 0], k, k)
    with pytest.raises(ValueError, match=r"rgb: image is 16x12 but color_intrinsics are for 20x12"):
        register_color(img, k, Intrinsics(20, 12, 20.0, 20.0, 10.0, 6.0))


def _folder(root: Path, depth_k: Intrinsics, color_k: Intrinsics | None) -> Path:
    root.mkdir(parents=True)
    k = depth_k.matrix()
    (root / "camera-intrinsics.txt").write_text("\n".join(" ".join(f"{x:g}" for x in row) for row in k) + "\n")
    if color_k is not None:
        kc = color_k.matrix()
        (root / "color-intrinsics.txt").write_text("\n".join(" ".join(f"{x:g}" for x in row) for row in kc) + "\n")
    rgb = _pattern(color_k or depth_k)
    assert cv2.imwrite(str(root / "frame-000000.color.png"), rgb[..., ::-1])
    assert cv2.imwrite(str(root / "frame-000000.depth.png"), np.full((depth_k.height, depth_k.width), 1500, np.uint16))
    (root / "frame-000000.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    return root


def test_reader_registers_with_color_intrinsics_file(tmp_path: Path) -> None:
    depth_k = Intrinsics(80, 60, 73.0, 73.0, 40.0, 30.0)
    color_k = Intrinsics(80, 60, 62.0, 62.0, 41.0, 29.0)
    ds = load(_folder(tmp_path / "k", depth_k, color_k))
    assert ds.color_intrinsics == color_k and any("color-intrinsics.txt" in n for n in ds.notes)
    rgb = ds[0].rgb
    err = np.abs(rgb.astype(np.int32) - _pattern(depth_k).astype(np.int32))[2:-2, 2:-2]
    assert err.max() <= 3
    raw = load(tmp_path / "k", color_intrinsics="none")
    assert raw.color_intrinsics is None
    np.testing.assert_array_equal(raw[0].rgb, _pattern(color_k))


def test_reader_leaves_other_cameras_alone(tmp_path: Path) -> None:
    depth_k = Intrinsics(80, 60, 73.0, 73.0, 40.0, 30.0)
    ds = load(_folder(tmp_path / "k", depth_k, None))
    assert ds.color_intrinsics is None
    with pytest.raises(ValueError, match="color_intrinsics: expected Intrinsics, 'auto' or 'none'"):
        load(tmp_path / "k", color_intrinsics="kinect")


def test_real_sevenscenes_is_registered(shared_data: Path) -> None:
    root = shared_data / "7scenes-kitchen"
    if not root.is_dir():
        pytest.skip(f"{root} not present (set O2V_DATA)")
    ds = load(root)
    assert ds.color_intrinsics == Intrinsics(640, 480, *KINECT_RGB)
    assert any("Kinect RGB camera" in n for n in ds.notes)
    raw_ds = load(root, color_intrinsics="none")
    assert raw_ds.color_intrinsics is None
    # warp frame 0's colors into frame 20 through frame 20's depth: registered colors agree across views
    psnr = {name: _warp_psnr(d[0], d[20]) for name, d in (("registered", ds), ("raw", raw_ds))}
    assert psnr["registered"] > psnr["raw"] + 3.0, psnr  # measured: 27.8 vs 23.1 dB


def _warp_psnr(src: object, dst: object) -> float:
    """PSNR of ``src``'s colors warped into ``dst`` through ``dst``'s depth, on co-visible pixels."""
    k = dst.intrinsics
    v, u = np.nonzero(dst.depth > 0)
    z = dst.depth[v, u].astype(np.float64)
    cam = np.stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z, np.ones_like(z)])
    p = np.linalg.inv(src.pose) @ dst.pose @ cam
    us, vs = k.fx * p[0] / p[2] + k.cx, k.fy * p[1] / p[2] + k.cy
    ok = (p[2] > 0.1) & (us >= 0) & (us <= k.width - 1) & (vs >= 0) & (vs <= k.height - 1)
    zs = src.depth[np.round(vs[ok]).astype(int), np.round(us[ok]).astype(int)]
    keep = np.flatnonzero(ok)[np.abs(zs - p[2][ok]) < 0.05]  # not occluded in src
    map_x = np.full(dst.depth.shape, -1, np.float32)
    map_y = np.full(dst.depth.shape, -1, np.float32)
    map_x[v[keep], u[keep]] = us[keep]
    map_y[v[keep], u[keep]] = vs[keep]
    warped = cv2.remap(src.rgb.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR)
    diff = warped[v[keep], u[keep]] - dst.rgb[v[keep], u[keep]].astype(np.float32)
    return float(10 * np.log10(255.0**2 / np.mean(diff**2)))
