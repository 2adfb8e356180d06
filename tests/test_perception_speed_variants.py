"""MobileSAM's faster settings against the float model at full size on a real 7-Scenes frame.

The bound (that of ``o2vmap bench perception --variants``): mean best-match IoU >= 0.85 both ways and the mask
count within 20%. The exact paths (onnxruntime graphs of the same float model) must match far closer.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from skimage import data

from conftest import data_root

pytest.importorskip("onnxruntime")

from o2vmap.bench.perception_variants import (  # noqa: E402
    COUNT_TOLERANCE,
    IOU_BOUND,
    BaselineSegmenter,
    downscale,
    matched_iou,
)
from o2vmap.perception import MaskSet, make_segmenter  # noqa: E402
from o2vmap.perception.config import MobileSamConfig  # noqa: E402

FRAME = 500


@pytest.fixture(scope="module")
def kitchen_frame() -> np.ndarray:
    root = data_root() / "7scenes-kitchen"
    if not root.is_dir():
        pytest.skip(f"7-Scenes kitchen not found at {root} (set O2V_DATA)")
    from o2vmap.datasets import load

    return downscale(load(root)[FRAME].rgb, 320)  # the cpu preset segments a 320-side copy


@pytest.fixture(scope="module")
def float_masks(kitchen_frame: np.ndarray) -> MaskSet:
    seg = make_segmenter("mobilesam", encoder_backend="torch", decoder_backend="torch")
    return seg.segment(kitchen_frame)


def _agreement(ref: MaskSet, other: MaskSet) -> tuple[float, float, float]:
    return float(matched_iou(ref, other).mean()), float(matched_iou(other, ref).mean()), len(other) / len(ref)


def test_onnxruntime_path_equals_the_float_model(kitchen_frame: np.ndarray, float_masks: MaskSet) -> None:
    seg = make_segmenter("mobilesam")
    assert seg.encoder_backend == "onnxruntime" and seg.decoder_backend == "onnxruntime"
    fwd, rev, ratio = _agreement(float_masks, seg.segment(kitchen_frame))
    assert len(float_masks) >= 10
    assert fwd >= 0.99 and rev >= 0.99 and ratio == pytest.approx(1.0, abs=0.05), (fwd, rev, ratio)


def test_previous_pipeline_equals_the_float_model(kitchen_frame: np.ndarray, float_masks: MaskSet) -> None:
    seg = BaselineSegmenter(MobileSamConfig())  # the bench's "before": previous decoder graph
    fwd, rev, ratio = _agreement(float_masks, seg.segment(kitchen_frame))
    assert fwd >= 0.99 and rev >= 0.99 and ratio == pytest.approx(1.0, abs=0.05), (fwd, rev, ratio)


@pytest.mark.parametrize(
    "options",
    [
        {"pad_to_square": False},
        {"encoder_int8": True},  # the cpu preset's
        {"decoder_int8": True},
        {"pad_to_square": False, "encoder_int8": True},
    ],
    ids=["nopad", "encoder-int8", "decoder-int8", "nopad-encoder-int8"],
)
def test_faster_settings_stay_within_the_bound(kitchen_frame: np.ndarray, float_masks: MaskSet, options: dict) -> None:
    fwd, rev, ratio = _agreement(float_masks, make_segmenter("mobilesam", **options).segment(kitchen_frame))
    assert min(fwd, rev) >= IOU_BOUND and abs(ratio - 1) <= COUNT_TOLERANCE, (fwd, rev, ratio)


@torch.inference_mode()
def test_lower_encoder_size_keeps_prompts_on_their_object() -> None:
    """At encoder_size 512 the prompt coordinates, grid and positional encoding follow the smaller input.

    A point on the cup of skimage's coffee photo must give a mask of the cup at both sizes (a wrong coordinate
    normalisation or encoding grid would segment somewhere else). Whether the lower size's automatic masks
    match the full size's is a separate, measured question (``bench perception --variants enc512``).
    """
    rgb = cv2.resize(data.coffee(), (640, 480), interpolation=cv2.INTER_AREA)
    point = np.array([[310.0, 175.0]])  # the cup's inside; the cup spans x 180-440, y 20-330
    masks = {}
    for size in (1024, 512):
        seg = make_segmenter("mobilesam", encoder_size=size)
        emb, input_size = seg.embed_image(rgb)
        assert emb.shape[-2:] == (size // 16, size // 16)
        valid = seg.valid_tokens(emb, input_size)
        assert valid == (math.ceil(input_size[0] / 16), math.ceil(input_size[1] / 16))
        logits, _ = seg.decode_points(emb, point, (480, 640), valid)
        low_h, low_w = math.ceil(input_size[0] / 4), math.ceil(input_size[1] / 4)
        up = F.interpolate(logits[:, None, :low_h, :low_w], (480, 640), mode="bilinear", align_corners=False)
        masks[size] = up[:, 0].numpy() > 0
    full, small = masks[1024], masks[512]
    inter = (full[:, None] & small[None]).reshape(3, 3, -1).sum(-1)
    union = (full[:, None] | small[None]).reshape(3, 3, -1).sum(-1)
    assert (inter / np.maximum(union, 1)).max() >= 0.8
    for m in small:
        ys, xs = np.nonzero(m)
        assert len(xs) and 150 <= xs.mean() <= 470 and ys.mean() <= 360  # on the cup and saucer
