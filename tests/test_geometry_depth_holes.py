"""Depth hole filling: planes come back, measured depth stays, bad input is named."""

from __future__ import annotations

import numpy as np
import pytest

from o2vmap.geometry import fill_depth_holes, valid_depth


def _plane(h: int = 60, w: int = 80) -> np.ndarray:
    """Depth of a tilted plane: inverse depth affine in the pixel coordinates (as any plane's is)."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return (1.0 / (0.5 + 0.004 * u + 0.002 * v)).astype(np.float32)


@pytest.mark.parametrize("stride", [1, 2, 4])
def test_a_hole_in_a_plane_is_filled_with_the_plane(stride: int) -> None:
    truth = _plane()
    depth = truth.copy()
    depth[20:35, 30:55] = 0.0  # a block without measurement
    depth[5, 5:9] = np.nan
    depth[50, 60] = -1.0
    depth[40, 10] = np.inf
    out = fill_depth_holes(depth, stride=stride)
    assert out.dtype == np.float32 and out.shape == depth.shape
    ok = valid_depth(depth)
    np.testing.assert_array_equal(out[ok], depth[ok])  # measured depth is kept exactly
    rel = np.abs(out[~ok] - truth[~ok]) / truth[~ok]
    assert rel.max() < 0.03, rel.max()  # measured: 1.6% (stride 1) to 2.3% (stride 4) at the block centre
    # the check can fail: a constant fill (the mean depth) is far off on this tilted plane
    flat = np.abs(depth[ok].mean() - truth[~ok]) / truth[~ok]
    assert flat.max() > 0.1


def test_frames_with_all_or_no_depth() -> None:
    d = _plane(12, 16)
    out = fill_depth_holes(d)
    np.testing.assert_array_equal(out, d)
    assert out is not d
    assert np.isnan(fill_depth_holes(np.zeros((12, 16)))).all()
    # measured pixels only between the grid points of the stride: filled at full resolution
    sparse = np.zeros((12, 16), np.float32)
    sparse[1::4, 1::4] = 2.0
    assert np.allclose(fill_depth_holes(sparse, stride=4), 2.0)


def test_bad_input_names_the_argument() -> None:
    with pytest.raises(ValueError, match=r"depth: expected a non-empty \(H, W\) array"):
        fill_depth_holes(np.zeros(5))
    with pytest.raises(ValueError, match=r"depth: expected a non-empty \(H, W\) array"):
        fill_depth_holes(np.zeros((0, 4)))
    with pytest.raises(ValueError, match="stride: expected an integer >= 1"):
        fill_depth_holes(np.ones((4, 4)), stride=0)
