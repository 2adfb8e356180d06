"""The intrinsics rule (check_intrinsics), the Intrinsics type, and resized / cropped views of a camera."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from o2vmap.geometry import FOCAL_RANGE, Intrinsics, check_intrinsics, view_intrinsics

W, H = 640, 480


def _k(fx: float = 500.0, fy: float = 500.0, cx: float = 319.5, cy: float = 239.5) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize(
    ("K", "size", "fragment"),
    [
        (_k(1e-30, 1e-30), (W, H), "fx = 1e-30"),  # issue 17: puts instances at 3e31 m
        (_k(1e30), (W, H), "fx = 1e+30"),
        (_k(500.0, 23.9), (W, H), "fy = 23.9"),  # just below 0.05 x min(W, H) = 24
        (_k(32001.0), (W, H), "fx = 32001"),  # just above 50 x max(W, H) = 32000
        (_k(-500.0), (W, H), "must be positive"),
        (_k(0.0), None, "must be positive"),
        (_k(cx=-641.0), (W, H), "cx = -641"),
        (_k(cy=1121.0), (W, H), "cy = 1121"),
        (_k(np.nan), (W, H), "finite"),
        (_k(cx=np.inf), None, "finite"),
        (np.eye(4), (W, H), "shape (3, 3)"),
        ([[500.0, 1.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]], (W, H), "pinhole"),  # skew
        ([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 2.0]], (W, H), "pinhole"),
        ("K", (W, H), "3x3 matrix of numbers"),
        (_k(), (0, H), "width"),
        (_k(), (W, 10.5), "height"),
        (_k(), (True, H), "width"),
    ],
)
def test_check_intrinsics_refuses_with_the_name_and_the_value(K: object, size: tuple | None, fragment: str) -> None:
    width, height = size if size is not None else (None, None)
    with pytest.raises(ValueError, match=r"^my_K: ") as error:
        check_intrinsics(K, width, height, "my_K")
    assert fragment in str(error.value)


def test_check_intrinsics_bounds_are_inclusive_and_stated() -> None:
    low, high = FOCAL_RANGE[0] * min(W, H), FOCAL_RANGE[1] * max(W, H)
    for fx in (low, high):
        check_intrinsics(_k(fx, fx), W, H)
    for cx, cy in ((-W, -W), (2 * W, H + W)):
        check_intrinsics(_k(cx=cx, cy=cy), W, H)
    out = check_intrinsics(_k().astype(np.float32).tolist(), W, H)
    assert out.dtype == np.float64 and out.shape == (3, 3)
    check_intrinsics(_k(1e-3, 1e-3))  # without a size: only the size-free part of the rule


def test_intrinsics_are_checked_on_construction() -> None:
    with pytest.raises(ValueError, match="Intrinsics: fx = 1e-30"):
        Intrinsics(W, H, 1e-30, 1e-30, 319.5, 239.5)
    with pytest.raises(ValueError, match="width and height"):
        Intrinsics(W, 0, 500.0, 500.0, 319.5, 239.5)
    with pytest.raises(ValueError, match="Intrinsics.fx"):
        Intrinsics(W, H, "a", 500.0, 319.5, 239.5)  # type: ignore[arg-type]
    k = Intrinsics(640.0, 480, 500, 500, 319.5, 239.5)  # type: ignore[arg-type]
    assert isinstance(k.width, int) and isinstance(k.fx, float)
    np.testing.assert_array_equal(k.check(), _k())
    object.__setattr__(k, "fx", 1e-30)  # altered in place after construction
    with pytest.raises(ValueError, match="^frame.intrinsics: fx = 1e-30"):
        k.check("frame.intrinsics")


@settings(max_examples=60, deadline=None)
@pytest.mark.parametrize(
    "camera", [Intrinsics(640, 480, 585.0, 585.0, 320.0, 240.0), Intrinsics(1200, 680, 600, 600, 599.5, 339.5)]
)
@given(
    width=st.integers(1, 4000),
    height=st.integers(1, 4000),
    crop=st.booleans(),
)
@example(width=1, height=4000, crop=True)
@example(width=4000, height=1, crop=False)
def test_views_of_a_sane_camera_stay_sane(camera: Intrinsics, width: int, height: int, crop: bool) -> None:
    # every resized or cropped view of a real camera (7-Scenes, Replica) passes the rule, even a 1 x 4000 one
    view = view_intrinsics(camera, width, height) if crop else camera.resized(width, height)
    assert (view.width, view.height) == (width, height)
    check_intrinsics(view.matrix(), width, height)


@pytest.mark.parametrize("size", [(320, 240), (320, 320), (64, 32), (40, 300), (17, 9), (1024, 8)])
def test_view_intrinsics_keep_square_pixels_and_the_center(size: tuple[int, int]) -> None:
    camera = Intrinsics(320, 240, 277.0, 270.0, 159.5, 119.5)  # slightly non-square pixels: their ratio is kept
    view = view_intrinsics(camera, *size)
    assert (view.width, view.height) == size
    assert view.fx / view.fy == pytest.approx(camera.fx / camera.fy, rel=1e-12)
    assert (view.cx, view.cy) == pytest.approx(((size[0] - 1) / 2, (size[1] - 1) / 2))
    # a centered crop of the camera: never wider than the camera's field of view on either axis, equal on one
    ratios = (view.width / view.fx / (camera.width / camera.fx), view.height / view.fy / (camera.height / camera.fy))
    assert max(ratios) == pytest.approx(1.0) and min(ratios) <= 1.0 + 1e-12
    with pytest.raises(ValueError, match="^height"):
        view_intrinsics(camera, 10, 0)


def test_view_intrinsics_keep_an_off_center_principal_point_in_place() -> None:
    camera = Intrinsics(320, 240, 277.0, 277.0, 150.0, 125.0)
    view = view_intrinsics(camera, 160, 120)  # same aspect: a plain scale by 1/2
    assert (view.fx, view.cx, view.cy) == pytest.approx((138.5, (150.0 + 0.5) / 2 - 0.5, (125.0 + 0.5) / 2 - 0.5))


def test_datasets_reexports_the_one_intrinsics_type() -> None:
    from o2vmap import datasets

    assert datasets.Intrinsics is Intrinsics
