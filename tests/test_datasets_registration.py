"""Color-to-depth registration: against a plain per-pixel reference, on the 7-Scenes reader, and on real frames."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from o2vmap.datasets import Intrinsics, load
from o2vmap.datasets.registration import register_color
from o2vmap.datasets.sevenscenes import KINECT_RGB, KINECT_RGB_TRANSLATION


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


_PLANE_N = np.array([0.2, -0.1, 1.0])
_PLANE_D = 1.2  # the plane n . X = d in depth-camera coordinates (depth about 1.2 m)


def _texture(points: np.ndarray) -> np.ndarray:
    """uint8 colors of world points on the plane (a pattern of 0.2-0.3 m periods)."""
    x, y = points[..., 0], points[..., 1]
    img = np.stack([np.sin(2 * np.pi * x / 0.25), np.cos(2 * np.pi * y / 0.2), np.sin(2 * np.pi * (x + y) / 0.3)], -1)
    return np.clip((img * 0.4 + 0.5) * 255, 0, 255).round().astype(np.uint8)


def _plane_points(k: Intrinsics, centre: np.ndarray) -> np.ndarray:
    """Where each pixel's ray of a camera at ``centre`` (depth-camera axes) meets the plane."""
    u, v = np.meshgrid(np.arange(k.width, dtype=np.float64), np.arange(k.height, dtype=np.float64))
    rays = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], -1)
    s = (_PLANE_D - _PLANE_N @ centre) / (rays @ _PLANE_N)
    return centre + s[..., None] * rays


def test_registration_through_depth_matches_the_ray_reference() -> None:
    # the color camera sits 8 cm beside the depth camera: a depth-camera point X is X + t in the color camera
    depth_k = Intrinsics(80, 60, 73.0, 73.0, 40.0, 30.0)
    color_k = Intrinsics(96, 72, 66.0, 65.0, 47.0, 36.5)
    t = np.array([-0.08, 0.01, 0.0])
    rgb = _texture(_plane_points(color_k, -t))
    seen = _plane_points(depth_k, np.zeros(3))
    depth = seen[..., 2].astype(np.float32)
    expected = _texture(seen).astype(np.int32)  # the reference: the plane's color along each depth ray
    depth[20:32, 25:45] = 0.0  # a hole: registered through the inpainted depth
    out = register_color(rgb, depth_k, color_k, depth, tuple(t))
    assert out.shape == (60, 80, 3) and out.dtype == np.uint8
    inner = np.s_[3:-3, 6:-6]
    err = np.abs(out.astype(np.int32) - expected)[inner]
    assert err.max() <= 8, err.max()  # bilinear resampling of an ~11 px period pattern (measured 6, hole or not)
    # without the baseline the same pixels are several pixels off (the check can fail)
    shared_centre = register_color(rgb, depth_k, color_k)
    assert np.abs(shared_centre.astype(np.int32) - expected)[inner].max() > 40
    # zero translation is the shared-centre registration and needs no depth
    np.testing.assert_array_equal(register_color(rgb, depth_k, color_k, None, (0.0, 0.0, 0.0)), shared_centre)


def test_registration_through_depth_bad_input() -> None:
    k = Intrinsics(16, 12, 20.0, 20.0, 8.0, 6.0)
    img = np.random.default_rng(1).integers(0, 256, (12, 16, 3), dtype=np.uint8)
    with pytest.raises(ValueError, match=r"depth: a translation needs the depth image of shape \(12, 16\), got none"):
        register_color(img, k, k, None, (0.02, 0.0, 0.0))
    with pytest.raises(ValueError, match=r"depth: a translation needs the depth image of shape \(12, 16\)"):
        register_color(img, k, k, np.ones((6, 8)), (0.02, 0.0, 0.0))
    with pytest.raises(ValueError, match="translation: expected 3 finite numbers"):
        register_color(img, k, k, np.ones((12, 16)), (0.02, float("nan"), 0.0))
    with pytest.raises(ValueError, match="translation: expected 3 finite numbers"):
        register_color(img, k, k, np.ones((12, 16)), (0.02, 0.0))
    # no depth at all in the frame: the shared-centre map (nothing to register through)
    out = register_color(img, k, k, np.zeros((12, 16)), (0.02, 0.0, 0.0))
    np.testing.assert_array_equal(out, img)
    # with depth the same translation moves the colors (the check above can fail)
    assert (register_color(img, k, k, np.full((12, 16), 0.5), (0.02, 0.0, 0.0)) != img).any()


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
    assert ds.color_translation == KINECT_RGB_TRANSLATION
    assert any("Kinect RGB camera" in n for n in ds.notes)
    raw_ds = load(root, color_intrinsics="none")
    assert raw_ds.color_intrinsics is None and raw_ds.color_translation is None
    centred = load(root, color_translation=None)
    assert centred.color_translation is None
    # warp frame 0's colors into frame 20 through frame 20's depth: registered colors agree across views
    psnr = {
        name: np.mean([_warp_psnr(d[a], d[b]) for a, b in ((0, 20), (40, 46), (80, 86))])
        for name, d in (("registered", ds), ("centred", centred), ("raw", raw_ds))
    }
    assert psnr["centred"] > psnr["raw"] + 3.0, psnr  # measured: 29.62 vs 25.34 dB (pairs 0-20, 40-46, 80-86)
    assert psnr["registered"] > psnr["centred"] + 0.3, psnr  # measured: 30.22 vs 29.62 dB
    with pytest.raises(ValueError, match="color_translation: needs a color camera"):
        load(root, color_intrinsics="none", color_translation=(0.02, 0.0, 0.0))
    with pytest.raises(ValueError, match="color_translation: expected a 3-tuple, 'auto' or None"):
        load(root, color_translation="kinect")
    with pytest.raises(ValueError, match="translation: expected 3 finite numbers"):
        load(root, color_translation=(0.02, 0.0))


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
