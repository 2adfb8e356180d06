from __future__ import annotations

import numpy as np
import pytest

from o2vmap.perception import MaskSet, make_embedder


def test_oracle_features_follow_ground_truth() -> None:
    emb = make_embedder("oracle", noise=0.0)
    assert emb.simulated and emb.name == "oracle" and "SIMULATED" in emb.label  # type: ignore[attr-defined]
    inst = np.zeros((20, 30), np.int32)
    inst[:, :10] = 1
    inst[:, 10:20] = 2
    masks = np.zeros((3, 20, 30), bool)
    masks[0, :, :10] = True  # all of the cup
    masks[1, :, 12:18] = True  # part of the chair
    masks[2, :, 20:] = True  # background only
    ms = MaskSet.from_masks(masks)
    feats, conf = emb.encode_masks(np.zeros((20, 30, 3), np.uint8), ms, instances=inst, classes={1: "cup", 2: "chair"})
    assert feats.shape == (3, 384)
    np.testing.assert_allclose(np.linalg.norm(feats[:2], axis=1), 1.0, atol=1e-5)
    text = emb.encode_text(["cup", "chair"])
    assert (feats[:2] @ text.T).argmax(1).tolist() == [0, 1]
    np.testing.assert_allclose(feats[0], text[0], atol=1e-5)  # fully visible, no noise: exactly the class
    # background pixels count as the class "background" (as a real embedder features floor and wall masks)
    np.testing.assert_allclose(feats[2], emb.encode_text(["background"])[0], atol=1e-5)
    assert conf.tolist() == pytest.approx([1.0, 1.0, 1.0])
    # without the background phrase: background-only masks cast no vote
    silent = make_embedder("oracle", noise=0.0, background_phrase=None)
    _, conf = silent.encode_masks(np.zeros((20, 30, 3), np.uint8), ms, instances=inst, classes={1: "cup", 2: "chair"})
    assert conf.tolist() == pytest.approx([1.0, 1.0, 0.0])
    # a mask half on the cup, half on background: an even mix of the two
    half = np.zeros((1, 20, 30), bool)
    half[:, :, 5:15] = True
    half[:, :, 10:] = False
    half[:, :10, 20:30] = True
    f, c = emb.encode_masks(
        np.zeros((20, 30, 3), np.uint8), MaskSet.from_masks(half), instances=inst, classes={1: "cup", 2: "chair"}
    )
    bg = emb.encode_text(["background"])[0]
    assert c.tolist() == pytest.approx([1.0])
    assert abs(float(f[0] @ text[0]) - float(f[0] @ bg)) < 0.05 + 0.5 * abs(float(text[0] @ bg))
    with pytest.raises(ValueError, match="instances"):
        emb.encode_masks(np.zeros((20, 30, 3), np.uint8), ms)


def _three_objects() -> tuple[np.ndarray, MaskSet, dict[int, str]]:
    """A 20 x 30 image of three objects side by side, one mask per object, repeated 100 times (300 masks)."""
    inst = np.zeros((20, 30), np.int32)
    for i in range(3):
        inst[:, 10 * i : 10 * i + 10] = i + 1
    masks = np.stack([inst == i + 1 for i in range(3)] * 100)
    return inst, MaskSet.from_masks(masks), {1: "cup", 2: "chair", 3: "lamp"}


def test_oracle_label_noise_swaps_to_another_class_at_the_set_rate() -> None:
    inst, ms, classes = _three_objects()
    rgb = np.zeros((20, 30, 3), np.uint8)
    emb = make_embedder("oracle", noise=0.0, label_noise=0.4, seed=3)
    feats, conf = emb.encode_masks(rgb, ms, instances=inst, classes=classes)
    text = emb.encode_text(["chair", "cup", "lamp"])  # sorted class order
    truth = np.array([1, 0, 2] * 100)  # cup, chair, lamp per mask in class order
    got = (feats @ text.T).argmax(1)
    wrong = got != truth
    # a swapped mask carries exactly another class's feature
    np.testing.assert_allclose(feats[wrong], text[got[wrong]], atol=1e-5)
    assert 0.3 < wrong.mean() < 0.5  # 300 draws at P = 0.4
    assert emb.counts == {"masks": 300, "swapped": int(wrong.sum())}  # type: ignore[attr-defined]
    # both other classes are drawn
    assert len(set(zip(truth[wrong].tolist(), got[wrong].tolist(), strict=True))) == 6
    assert conf.tolist() == pytest.approx([1.0] * 300)  # the confidence is not what gives a mistake away
    # seeded: the same seed draws the same mistakes; P = 0 is the plain oracle
    again = make_embedder("oracle", noise=0.0, label_noise=0.4, seed=3)
    np.testing.assert_array_equal(again.encode_masks(rgb, ms, instances=inst, classes=classes)[0], feats)
    clean = make_embedder("oracle", noise=0.0, label_noise=0.0, seed=3)
    plain = clean.encode_masks(rgb, ms, instances=inst, classes=classes)[0]
    assert ((plain @ text.T).argmax(1) == truth).all()
    every = make_embedder("oracle", noise=0.0, label_noise=1.0)
    assert ((every.encode_masks(rgb, ms, instances=inst, classes=classes)[0] @ text.T).argmax(1) != truth).all()


def test_oracle_feature_noise_perturbs_unit_features() -> None:
    inst, ms, classes = _three_objects()
    rgb = np.zeros((20, 30, 3), np.uint8)
    clean = make_embedder("oracle", noise=0.0).encode_masks(rgb, ms, instances=inst, classes=classes)[0]
    emb = make_embedder("oracle", noise=0.0, feature_noise=0.05, seed=1)
    noisy = emb.encode_masks(rgb, ms, instances=inst, classes=classes)[0]
    np.testing.assert_allclose(np.linalg.norm(noisy, axis=1), 1.0, atol=1e-5)
    cosine = (noisy * clean).sum(1)
    # 384 dimensions of std 0.05: |noise| ~ 0.98, so cos ~ 1 / sqrt(1 + 0.96) ~ 0.71
    assert 0.6 < cosine.mean() < 0.8 and cosine.std() < 0.05
    with pytest.raises(ValueError, match="feature_noise"):
        make_embedder("oracle", feature_noise=-0.1)
    with pytest.raises(ValueError, match="label_noise"):
        make_embedder("oracle", label_noise=1.5)
