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
