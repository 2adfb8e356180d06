from __future__ import annotations

import numpy as np
import pytest
from skimage import data

from o2vmap.perception import MaskSet, make_segmenter, to_label_maps


def test_felzenszwalb_partitions_the_image() -> None:
    rgb = data.coffee()[::2, ::2].copy()  # 200x300
    ms = make_segmenter("felzenszwalb", max_side=0).segment(rgb)
    assert isinstance(ms, MaskSet) and 2 <= len(ms) <= 500
    assert ms.masks.shape[1:] == rgb.shape[:2]
    np.testing.assert_array_equal(ms.masks.sum(axis=0), 1)  # disjoint cover
    lab = to_label_maps(ms, min_area=0)
    assert (lab[0] >= 0).all() and (lab[1:] == -1).all()
    np.testing.assert_array_equal(ms.masks[lab[0], np.arange(200)[:, None], np.arange(300)[None, :]], True)


def test_felzenszwalb_downscaled_matches_full_resolution_shape() -> None:
    rgb = data.astronaut()  # 512x512
    ms = make_segmenter("felzenszwalb", max_side=256).segment(rgb)
    assert ms.masks.shape[1:] == (512, 512) and len(ms) >= 2
    np.testing.assert_array_equal(ms.masks.sum(axis=0), 1)


def test_gt_segmenter() -> None:
    inst = np.zeros((10, 12), dtype=np.uint16)
    inst[2:5, 3:9] = 7
    inst[6:, :] = 2
    seg = make_segmenter("gt")
    ms = seg.segment(np.zeros((10, 12, 3), np.uint8), instances=inst)
    assert seg.last_instance_ids.tolist() == [2, 7]
    assert ms.areas.tolist() == [48, 18]
    assert len(seg.segment(np.zeros((10, 12, 3), np.uint8), instances=np.zeros((10, 12), np.int32))) == 0
    with pytest.raises(ValueError, match="instance"):
        seg.segment(np.zeros((10, 12, 3), np.uint8))
    with pytest.raises(ValueError, match="instances"):
        seg.segment(np.zeros((10, 12, 3), np.uint8), instances=np.zeros((9, 12), np.int32))


@pytest.mark.parametrize(
    ("rgb", "error", "match"),
    [
        (np.zeros((10, 10, 3), np.float32), TypeError, "uint8"),
        (np.zeros((10, 10), np.uint8), ValueError, r"\(H, W, 3\)"),
        (np.zeros((10, 10, 4), np.uint8), ValueError, r"\(H, W, 3\)"),
        (np.zeros((0, 10, 3), np.uint8), ValueError, "empty"),
        ([[1, 2, 3]], TypeError, "numpy"),
    ],
)
def test_bad_images_are_refused(rgb: object, error: type[Exception], match: str) -> None:
    with pytest.raises(error, match=match):
        make_segmenter("felzenszwalb").segment(rgb)  # type: ignore[arg-type]


def test_uniform_image_is_one_segment() -> None:
    ms = make_segmenter("felzenszwalb").segment(np.zeros((30, 40, 3), np.uint8))
    assert len(ms) == 1 and ms.areas.tolist() == [1200]


def test_unknown_backend_names() -> None:
    with pytest.raises(ValueError, match="unknown segmenter"):
        make_segmenter("nope")
    with pytest.raises(TypeError):
        make_segmenter("felzenszwalb", bogus=1)
