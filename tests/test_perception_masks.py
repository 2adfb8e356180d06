from __future__ import annotations

import numpy as np
import pytest

from o2vmap.perception import MaskSet, masks_to_boxes, to_label_maps


def _reference_label_maps(mask_set: MaskSet, num_scales: int, min_area: int) -> np.ndarray:
    """Plain per-pixel reference: sort covering masks by score (stable), take the first ones."""
    m, h, w = mask_set.masks.shape
    out = np.full((num_scales, h, w), -1, dtype=np.int32)
    order = np.argsort(-mask_set.scores, kind="stable")
    keep = [i for i in order if mask_set.masks[i].sum() >= max(min_area, 1)]
    for y in range(h):
        for x in range(w):
            ids = [i for i in keep if mask_set.masks[i, y, x]][:num_scales]
            out[: len(ids), y, x] = ids
    return out


def test_boxes_are_tight_and_exclusive() -> None:
    masks = np.zeros((2, 6, 8), dtype=bool)
    masks[0, 1:4, 2:7] = True
    boxes = masks_to_boxes(masks)
    assert boxes.dtype == np.int32
    assert boxes[0].tolist() == [2, 1, 7, 4]
    assert boxes[1].tolist() == [0, 0, 0, 0]  # empty mask


def test_label_maps_match_reference_on_random_masks() -> None:
    rng = np.random.default_rng(3)
    masks = np.zeros((7, 12, 15), dtype=bool)
    for i in range(7):
        y0, x0 = rng.integers(0, 8, 2)
        masks[i, y0 : y0 + rng.integers(2, 8), x0 : x0 + rng.integers(2, 9)] = True
    scores = rng.random(7).astype(np.float32)
    scores[2] = scores[4]  # a tie: set order decides
    ms = MaskSet.from_masks(masks, scores)
    for num_scales, min_area in ((3, 0), (3, 10), (1, 5), (5, 0)):
        got = to_label_maps(ms, num_scales=num_scales, min_area=min_area)
        assert got.dtype == np.int32 and got.shape == (num_scales, 12, 15)
        np.testing.assert_array_equal(got, _reference_label_maps(ms, num_scales, min_area))


def test_label_maps_best_first_and_consistent_with_masks() -> None:
    masks = np.zeros((3, 4, 4), dtype=bool)
    masks[0] = True  # whole image, low score
    masks[1, :2] = True  # top half, best
    masks[2, :, :2] = True  # left half, middle
    ms = MaskSet.from_masks(masks, np.array([0.1, 0.9, 0.5]))
    lab = to_label_maps(ms, min_area=0)
    assert lab[:, 0, 0].tolist() == [1, 2, 0]
    assert lab[:, 3, 3].tolist() == [0, -1, -1]
    assert lab[:, 3, 0].tolist() == [2, 0, -1]


def test_small_masks_dropped() -> None:
    masks = np.zeros((2, 20, 20), dtype=bool)
    masks[0, :5, :5] = True  # 25 px
    masks[1, 10:, 10:] = True  # 100 px
    lab = to_label_maps(MaskSet.from_masks(masks), min_area=50)
    assert set(np.unique(lab).tolist()) == {-1, 1}


def test_empty_and_all_zero_masks_give_empty_maps() -> None:
    lab = to_label_maps(MaskSet.empty(5, 6))
    assert lab.shape == (3, 5, 6) and (lab == -1).all()
    zero = MaskSet.from_masks(np.zeros((4, 5, 6), dtype=bool))
    assert (to_label_maps(zero, min_area=0) == -1).all()


def test_bad_input_errors_name_the_argument() -> None:
    with pytest.raises(ValueError, match="masks"):
        MaskSet.from_masks(np.zeros((5, 6), dtype=bool))
    with pytest.raises(ValueError, match="scores"):
        MaskSet.from_masks(np.zeros((2, 5, 6), dtype=bool), np.ones(3))
    with pytest.raises(ValueError, match="finite"):
        MaskSet.from_masks(np.zeros((1, 5, 6), dtype=bool), np.array([np.nan]))
    with pytest.raises(TypeError, match="masks"):
        MaskSet(np.zeros((1, 5, 6), dtype=np.uint8), np.ones(1, np.float32), np.zeros((1, 4), np.int32))
    with pytest.raises(TypeError, match="mask_set"):
        to_label_maps(np.zeros((1, 5, 6), dtype=bool))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="num_scales"):
        to_label_maps(MaskSet.empty(2, 2), num_scales=0)


def test_subset_keeps_order() -> None:
    masks = np.zeros((3, 4, 4), dtype=bool)
    masks[0, 0, 0] = masks[1, 1, 1] = masks[2, 2, 2] = True
    ms = MaskSet.from_masks(masks, np.array([0.1, 0.2, 0.3]))
    sub = ms.subset(np.array([2, 0]))
    assert sub.scores.tolist() == pytest.approx([0.3, 0.1])
    assert sub.boxes[0].tolist() == [2, 2, 3, 3]
