from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from skimage import data

from o2vmap.perception import MaskSet, make_segmenter, to_label_maps
from o2vmap.perception.amg import masks_to_boxes_torch, point_grid, stability_score
from o2vmap.perception.config import MobileSamConfig
from o2vmap.perception.masks import masks_to_boxes
from o2vmap.perception.mobilesam import MobileSamSegmenter, packaged_checkpoint
from o2vmap.perception.threads import perception_threads
from o2vmap.perception.tiny_vit import TinyViT

# cup, saucer and spoon of skimage's coffee image resized to 640x480 (x0, y0, x1, y1)
CUP_AND_SAUCER = (75, 15, 520, 475)
CUP = (180, 20, 440, 330)


@pytest.fixture(scope="module")
def coffee() -> np.ndarray:
    return cv2.resize(data.coffee(), (640, 480), interpolation=cv2.INTER_AREA)


@pytest.fixture(scope="module")
def segmenter() -> MobileSamSegmenter:
    return make_segmenter("mobilesam")  # type: ignore[return-value]


@pytest.fixture(scope="module")
def coffee_masks(segmenter: MobileSamSegmenter, coffee: np.ndarray) -> MaskSet:
    return segmenter.segment(coffee)


def test_checkpoint_loads_strictly() -> None:
    state = torch.load(packaged_checkpoint(), map_location="cpu", weights_only=True)
    encoder = TinyViT()
    sub = {k[len("image_encoder.") :]: v for k, v in state.items() if k.startswith("image_encoder.")}
    result = encoder.load_state_dict(sub, strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    assert sum(v.numel() for v in state.values()) == 10_140_231


def test_mobilesam_masks_cover_the_cup(segmenter: MobileSamSegmenter, coffee_masks: MaskSet) -> None:
    ms = coffee_masks
    assert segmenter.points_per_side == 8  # CPU default
    assert ms.masks.shape[1:] == (480, 640) and ms.scores.dtype == np.float32
    assert (ms.scores > 0).all() and (ms.scores < 1.5).all()  # predicted IoU x stability (IoU may exceed 1)
    x0, y0, x1, y1 = CUP_AND_SAUCER
    inside = ms.masks[:, y0:y1, x0:x1].reshape(len(ms), -1).sum(1) / ms.areas
    on_cup = ms.subset(inside >= 0.9)
    assert len(on_cup) >= 5, f"only {len(on_cup)} masks on the cup/saucer/spoon"
    cx0, cy0, cx1, cy1 = CUP
    covered = on_cup.masks.any(0)[cy0:cy1, cx0:cx1].mean()
    assert covered >= 0.7, f"masks cover only {covered:.0%} of the cup box"
    np.testing.assert_array_equal(ms.boxes, masks_to_boxes(ms.masks))


def test_label_maps_consistent_with_mobilesam_masks(coffee_masks: MaskSet) -> None:
    ms = coffee_masks
    lab = to_label_maps(ms, min_area=100)
    assert lab.shape == (3, 480, 640) and lab.dtype == np.int32
    yy, xx = np.mgrid[:480, :640]
    for k in range(3):
        has = lab[k] >= 0
        assert ms.masks[lab[k][has], yy[has], xx[has]].all()  # every label's mask covers its pixel
    # scales are best first and distinct per pixel
    s = np.where(lab >= 0, ms.scores[np.maximum(lab, 0)], -np.inf)
    assert (s[0] >= s[1]).all() and (s[1] >= s[2]).all()
    both = (lab[0] >= 0) & (lab[1] >= 0)
    assert (lab[0][both] != lab[1][both]).all()
    # a pixel is left out of scale k only if fewer than k+1 kept masks cover it
    kept = ms.areas >= 100
    depth = ms.masks[kept].sum(0)
    np.testing.assert_array_equal((lab >= 0).sum(0), np.minimum(depth, 3))


def test_fast_generator_matches_segment_anything_reference(
    segmenter: MobileSamSegmenter, coffee_masks: MaskSet, coffee: np.ndarray
) -> None:
    config = MobileSamConfig(points_per_side=4)
    fast_segmenter = MobileSamSegmenter(config)
    fast_segmenter._last_embedding = segmenter._last_embedding  # same model and frame: reuse the encoding
    fast = fast_segmenter.segment(coffee)
    ref = MobileSamSegmenter(config, reference=True).segment(coffee)
    assert len(ref) >= 2
    inter = (fast.masks[:, None] & ref.masks[None]).reshape(len(fast), len(ref), -1).sum(-1)
    union = (fast.masks[:, None] | ref.masks[None]).reshape(len(fast), len(ref), -1).sum(-1)
    iou = inter / np.maximum(union, 1)
    # every reference mask has a near-identical fast mask (low-res filtering may flip a borderline one)
    matched = iou.max(0) >= 0.9
    assert matched.mean() >= 0.8, iou.max(0)
    assert abs(len(fast) - len(ref)) <= max(1, len(ref) // 5)


def test_helpers_match_plain_references() -> None:
    rng = np.random.default_rng(1)
    masks = rng.random((5, 9, 11)) > 0.8
    masks[2] = False
    np.testing.assert_array_equal(masks_to_boxes_torch(torch.from_numpy(masks)).numpy(), masks_to_boxes(masks))
    logits = torch.randn(4, 16, 16) * 3
    hi, lo = (logits > 1).flatten(1).sum(1), (logits > -1).flatten(1).sum(1)
    np.testing.assert_allclose(stability_score(logits, 0.0, 1.0).numpy(), (hi / lo).numpy(), rtol=1e-6)
    grid = point_grid(2, 100, 200)
    np.testing.assert_allclose(grid, [[50, 25], [150, 25], [50, 75], [150, 75]])


def test_mobilesam_bad_input(segmenter: MobileSamSegmenter) -> None:
    with pytest.raises(TypeError, match="uint8"):
        segmenter.segment(np.zeros((32, 32, 3), np.float64))
    with pytest.raises(ValueError, match="empty"):
        segmenter.segment(np.zeros((32, 0, 3), np.uint8))
    with pytest.raises(FileNotFoundError, match="checkpoint"):
        make_segmenter("mobilesam", checkpoint="/nonexistent/mobile_sam.pt")
    with pytest.raises(ValueError, match="checkpoint"):
        make_segmenter("sam")
    with pytest.raises(FileNotFoundError, match="SAM checkpoint"):
        make_segmenter("sam", checkpoint="/nonexistent/sam_vit_b.pth")
    with pytest.raises(ValueError, match="model_type"):
        make_segmenter("sam", checkpoint="/nonexistent/sam_vit_b.pth", model_type="vit_x")


def test_fast_decoders_match_segment_anything_decoder(
    segmenter: MobileSamSegmenter, coffee_masks: MaskSet, coffee: np.ndarray
) -> None:
    embeddings, _ = segmenter.embed_image(coffee)
    points = np.array([[320.0, 200.0], [100.0, 50.0], [400.0, 330.0]])
    plain = MobileSamSegmenter(MobileSamConfig(shared_decoder=False))
    shared_torch = MobileSamSegmenter(MobileSamConfig(decoder_backend="torch"))
    fast = [shared_torch]
    if segmenter.decoder_backend == "onnxruntime":
        fast.append(segmenter)
    assert plain.decoder_backend == "torch" and shared_torch.decoder_backend == "torch"
    for multimask, valid in ((True, None), (False, None), (True, (48, 64))):
        for seg in (plain, *fast):
            seg.config.multimask = multimask
        try:
            ref_logits, ref_iou = plain.decode_points(embeddings, points, (480, 640), valid)
            side = (192, 256) if valid else (256, 256)  # the 1024 x 768 input's tokens only, or the whole grid
            for seg in fast:
                logits, iou = seg.decode_points(embeddings, points, (480, 640), valid)
                assert logits.shape == ref_logits.shape == (3 * (3 if multimask else 1), *side)
                torch.testing.assert_close(logits, ref_logits, atol=2e-3, rtol=1e-4)
                torch.testing.assert_close(iou, ref_iou, atol=1e-4, rtol=1e-4)
        finally:
            for seg in (plain, *fast):
                seg.config.multimask = True


def test_onnxruntime_decoder_is_the_cpu_default(segmenter: MobileSamSegmenter) -> None:
    pytest.importorskip("onnxruntime")
    assert segmenter.decoder_backend == "onnxruntime" and segmenter.encoder_backend == "onnxruntime"
    assert segmenter.points_per_batch == 16
    with pytest.raises(ValueError, match="decoder_backend"):
        make_segmenter("mobilesam", decoder_backend="tensorrt")


def test_embedding_memo_is_keyed_on_pixels(segmenter: MobileSamSegmenter, coffee: np.ndarray) -> None:
    first, size = segmenter.embed_image(coffee)
    again, _ = segmenter.embed_image(coffee.copy())
    assert again is first and size == (768, 1024)
    changed = coffee.copy()
    changed[:40] = 0
    other, _ = segmenter.embed_image(changed)
    assert other is not first and not torch.equal(other, first)


def test_unpadded_encoding_uses_the_image_tokens_only(coffee: np.ndarray) -> None:
    seg = make_segmenter("mobilesam", pad_to_square=False)
    embeddings, size = seg.embed_image(coffee)
    assert size == (768, 1024) and embeddings.shape == (1, 256, 48, 64)
    assert seg.valid_tokens(embeddings, size) == (48, 64)
    masks = seg.segment(coffee)
    assert masks.masks.shape[1:] == (480, 640) and len(masks) >= 5
    report = perception_threads(seg, object())
    assert report["segmenter"]["encoder"]["backend"] == seg.encoder_backend and report["embedder"] == {}
