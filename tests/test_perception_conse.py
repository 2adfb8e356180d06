from __future__ import annotations

import numpy as np
import pytest
from skimage import data

from o2vmap.perception import MaskSet, make_embedder
from o2vmap.perception.efficientnet_lite import (
    EfficientNetLite0,
    load_efficientnet_lite0,
    packaged_weights_path,
)

QUERIES = [
    "a cat",
    "a dog",
    "espresso",
    "a cup of coffee",
    "a rocket",
    "a car",
    "a person",
    "a tree",
    "a chair",
    "a bicycle",
]


@pytest.fixture(scope="module")
def conse():
    return make_embedder("conse")


def _whole(rgb: np.ndarray) -> MaskSet:
    return MaskSet.from_masks(np.ones((1, *rgb.shape[:2]), dtype=bool))


def test_strict_load_of_efficientnet_lite0() -> None:
    state = __import__("torch").load(packaged_weights_path(), map_location="cpu", weights_only=True)
    assert len(state) == 296
    model = EfficientNetLite0()
    result = model.load_state_dict(state, strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    assert isinstance(load_efficientnet_lite0(), EfficientNetLite0)


@pytest.mark.parametrize(
    ("image", "expected"),
    [("chelsea", {"a cat"}), ("coffee", {"espresso", "a cup of coffee"}), ("rocket", {"a rocket"})],
)
def test_conse_ranks_the_right_query_first(conse, image: str, expected: set[str]) -> None:
    rgb = getattr(data, image)()
    feats, conf = conse.encode_masks(rgb, _whole(rgb))
    assert feats.shape == (1, 384) and feats.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(feats, axis=1), 1.0, atol=1e-5)
    assert conf.tolist() == [1.0]
    sims = feats @ conse.encode_text(QUERIES).T
    assert QUERIES[int(sims[0].argmax())] in expected


def test_conse_batches_masks_consistently(conse) -> None:
    rgb = data.coffee()[::2, ::2].copy()
    masks = np.zeros((3, *rgb.shape[:2]), dtype=bool)
    masks[0] = True
    masks[1, 20:150, 40:260] = True
    masks[2, :60, :] = True
    ms = MaskSet.from_masks(masks, np.array([0.9, 0.5, 1.5]))
    feats, conf = conse.encode_masks(rgb, ms)
    assert feats.shape == (3, 384)
    assert conf.tolist() == pytest.approx([0.9, 0.5, 1.0])
    one, _ = conse.encode_masks(rgb, ms.subset(np.array([1])))
    np.testing.assert_allclose(one[0], feats[1], atol=1e-4)
    assert conse.name == "conse" and conse.dim == 384 and not conse.simulated


def test_conse_bad_input(conse) -> None:
    rgb = np.zeros((20, 30, 3), np.uint8)
    feats, conf = conse.encode_masks(rgb, MaskSet.empty(20, 30))
    assert feats.shape == (0, 384) and conf.shape == (0,)
    with pytest.raises(ValueError, match="without pixels"):
        conse.encode_masks(rgb, MaskSet.from_masks(np.zeros((2, 20, 30), bool)))
    with pytest.raises(ValueError, match="mask_set"):
        conse.encode_masks(rgb, MaskSet.empty(21, 30))
    with pytest.raises(TypeError, match="rgb"):
        conse.encode_masks(rgb.astype(np.float32), MaskSet.empty(20, 30))
    with pytest.raises(TypeError, match="texts"):
        conse.encode_text("a cat")
    assert conse.encode_text([]).shape == (0, 384)


def test_conse_relevancy_prefers_the_right_query(conse) -> None:
    rgb = data.chelsea()
    feats, _ = conse.encode_masks(rgb, _whole(rgb))
    rel = conse.relevancy(feats, ["a cat", "a rocket"])
    assert rel.shape == (1, 2) and rel[0, 0] > rel[0, 1]


def test_class_embeddings_cache_matches_fresh_encoding(conse, tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("O2VMAP_CACHE", str(tmp_path))
    first = conse._class_embeddings()  # computed and written
    files = list((tmp_path / "conse").glob("class_embeddings_*.npy"))
    assert len(files) == 1
    np.testing.assert_allclose(np.load(files[0]), first)
    np.testing.assert_allclose(conse._class_embeddings(), first)  # read back
    np.testing.assert_allclose(conse.class_embeddings.numpy(), first, atol=1e-6)


@pytest.mark.parametrize(("kernel", "stride", "size"), [(3, 1, 17), (5, 1, 16), (3, 2, 224), (5, 2, 15), (1, 1, 9)])
def test_same_padding_conv_matches_plain_tensorflow_padding(kernel: int, stride: int, size: int) -> None:
    import math

    import torch
    import torch.nn.functional as F

    from o2vmap.perception.efficientnet_lite import Conv2dSame

    torch.manual_seed(0)
    conv = Conv2dSame(4, 4, kernel, stride=stride, groups=4, bias=False)
    x = torch.randn(2, 4, size, size)
    total = max((math.ceil(size / stride) - 1) * stride + kernel - size, 0)  # TF "same": extra on bottom/right
    ref = F.conv2d(F.pad(x, [total // 2, total - total // 2] * 2), conv.weight, None, stride, 0, 1, 4)
    torch.testing.assert_close(conv(x), ref)
    assert conv(x).shape[-1] == math.ceil(size / stride)


def test_onnxruntime_classifier_matches_torch(conse) -> None:
    pytest.importorskip("onnxruntime")
    assert conse.backend == "onnxruntime"  # the CPU default when onnxruntime is installed
    plain = make_embedder("conse", backend="torch")
    assert plain.backend == "torch"
    crops = np.random.default_rng(0).integers(0, 256, (5, 224, 224, 3), dtype=np.uint8)
    crops[0] = 127  # a blank crop
    np.testing.assert_allclose(conse.class_probabilities(crops), plain.class_probabilities(crops), atol=2e-5)
    rgb = data.coffee()
    masks = MaskSet.from_masks(np.ones((1, *rgb.shape[:2]), dtype=bool))
    np.testing.assert_allclose(conse.encode_masks(rgb, masks)[0], plain.encode_masks(rgb, masks)[0], atol=1e-5)
