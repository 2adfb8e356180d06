from __future__ import annotations

import numpy as np
import pytest
import torch

from o2vmap.perception import MaskSet, make_embedder
from o2vmap.perception.clip import ClipEmbedder, find_local_clip_weights
from o2vmap.perception.config import ClipConfig
from o2vmap.perception.embedder import mask_crops


@pytest.fixture(scope="module")
def clip() -> ClipEmbedder:
    # random weights: shapes, batching, normalisation and devices only
    return make_embedder("clip", model_name="ViT-B-16", allow_random_weights=True, batch_size=2)  # type: ignore[return-value]


def _masks(h: int = 48, w: int = 64) -> MaskSet:
    masks = np.zeros((3, h, w), dtype=bool)
    masks[0] = True
    masks[1, 5:30, 10:40] = True
    masks[2, 30:, 50:] = True
    return MaskSet.from_masks(masks, np.array([0.95, 0.4, 1.2]))


def test_clip_random_weights_unit_norm_features(clip: ClipEmbedder) -> None:
    assert clip.random_weights and "random" in clip.weights and clip.name == "clip" and clip.dim == 512
    rgb = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    feats, conf = clip.encode_masks(rgb, _masks())
    assert feats.shape == (3, 512) and feats.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(feats, axis=1), 1.0, atol=1e-5)
    assert conf.tolist() == pytest.approx([0.95, 0.4, 1.0])
    # batch of 2 + 1 equals one-at-a-time encoding
    crops = mask_crops(rgb, _masks(), clip.config)
    single = np.concatenate([clip.encode_crops(crops[i : i + 1]) for i in range(3)])
    np.testing.assert_allclose(single, feats, atol=1e-4)
    text = clip.encode_text(["a cat", "a dog", "a cup"])
    assert text.shape == (3, 512) and text.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(text, axis=1), 1.0, atol=1e-5)
    assert clip.relevancy(feats, ["a cat"]).shape == (3, 1)


def test_clip_empty_and_bad_input(clip: ClipEmbedder) -> None:
    rgb = np.zeros((48, 64, 3), np.uint8)
    feats, conf = clip.encode_masks(rgb, MaskSet.empty(48, 64))
    assert feats.shape == (0, 512) and conf.shape == (0,)
    assert clip.encode_text([]).shape == (0, 512)
    with pytest.raises(ValueError, match="without pixels"):
        clip.encode_masks(rgb, MaskSet.from_masks(np.zeros((1, 48, 64), bool)))
    with pytest.raises(TypeError, match="texts"):
        clip.encode_text("a cat")


def test_clip_without_local_weights_refuses(tmp_path) -> None:
    assert find_local_clip_weights(ClipConfig(pretrained=str(tmp_path / "missing.pt"), cache_dir=str(tmp_path))) is None
    with pytest.raises(FileNotFoundError, match="no local CLIP weights"):
        ClipEmbedder(ClipConfig(pretrained="openai", cache_dir=str(tmp_path)))


def test_cached_pretrained_tag_is_found_offline(tmp_path) -> None:
    # Hugging Face hub cache layout for the tag's repository; nothing is downloaded
    repo = tmp_path / "models--timm--vit_base_patch16_clip_224.openai"
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text("abc123")
    weights = repo / "snapshots" / "abc123" / "open_clip_pytorch_model.bin"
    weights.parent.mkdir(parents=True)
    weights.write_bytes(b"not really weights")
    config = ClipConfig(model_name="ViT-B-16", pretrained="openai", cache_dir=str(tmp_path))
    assert find_local_clip_weights(config) == weights
    assert find_local_clip_weights(ClipConfig(model_name="ViT-B-16", cache_dir=str(tmp_path))) == weights


def test_clip_loads_a_local_checkpoint_file(tmp_path) -> None:
    small = ClipEmbedder(ClipConfig(model_name="ViT-S-32", allow_random_weights=True))  # small: quick to save
    path = tmp_path / "clip.pt"
    torch.save(small.model.state_dict(), path)
    loaded = ClipEmbedder(ClipConfig(model_name="ViT-S-32", pretrained=str(path)))
    assert not loaded.random_weights and str(path) in loaded.weights
    np.testing.assert_allclose(loaded.encode_text(["a cup"]), small.encode_text(["a cup"]), atol=1e-5)
    rgb = np.full((48, 64, 3), 90, np.uint8)
    np.testing.assert_allclose(loaded.encode_masks(rgb, _masks())[0], small.encode_masks(rgb, _masks())[0], atol=1e-5)


def test_device_config() -> None:
    with pytest.raises(ValueError, match="fp16"):
        ClipEmbedder(ClipConfig(allow_random_weights=True, fp16=True))
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="CUDA"):
            ClipEmbedder(ClipConfig(allow_random_weights=True, device="cuda"))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_clip_fp16_on_cuda() -> None:
    emb = ClipEmbedder(ClipConfig(allow_random_weights=True, device="cuda"))
    assert emb.dtype == torch.float16
    feats, _ = emb.encode_masks(np.zeros((48, 64, 3), np.uint8) + 100, _masks())
    assert feats.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(feats, axis=1), 1.0, atol=1e-3)


def test_auto_says_which_backend_it_chose(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path))
    monkeypatch.setenv("HOME", str(tmp_path))
    emb = make_embedder("auto", cache_dir=str(tmp_path))
    assert emb.name == "conse"
    assert emb.auto_choice.startswith("conse:") and "not CLIP" in emb.auto_choice  # type: ignore[attr-defined]


def test_offline_refusal_names_the_switch_and_the_places(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    with pytest.raises(FileNotFoundError) as error:
        ClipEmbedder(ClipConfig(pretrained="openai", cache_dir=str(tmp_path)))
    message = str(error.value)
    assert "perception.embedders.clip.download=true" in message and "'openai'" in message
    assert str(tmp_path) in message and str(tmp_path / "hf" / "hub") in message
    # auto falls back to ConSE offline and says how to get CLIP
    from o2vmap.perception.config import ConseConfig
    from o2vmap.perception.registry import _make_auto

    auto = _make_auto(ClipConfig(cache_dir=str(tmp_path)), ConseConfig())
    assert auto.name == "conse" and "download=true" in auto.auto_choice  # type: ignore[attr-defined]


def test_download_opt_in_fetches_the_tag(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    import open_clip

    real = open_clip.create_model
    calls: list[dict] = []

    def fake_create_model(model_name: str, pretrained: str | None = None, **kwargs: object) -> torch.nn.Module:
        calls.append({"model_name": model_name, "pretrained": pretrained, **kwargs})
        return real(model_name, pretrained=None, device="cpu")  # no network in tests: random weights stand in

    monkeypatch.setattr(open_clip, "create_model", fake_create_model)
    from o2vmap.perception.clip import download_tag

    assert download_tag(ClipConfig(model_name="ViT-B-16", download=True)) == "openai"  # the model's first tag
    tag = "some_tag"  # ViT-S-32 (small: quick to build) has no pretrained tag of its own
    config = ClipConfig(model_name="ViT-S-32", pretrained=tag, cache_dir=str(tmp_path), download=True)
    embedder = ClipEmbedder(config)
    assert calls[-1]["pretrained"] == tag and calls[-1]["cache_dir"] == str(tmp_path)
    assert not embedder.random_weights and "downloaded" in embedder.weights

    def failing(*args: object, **kwargs: object) -> torch.nn.Module:
        raise OSError("no route to host")

    monkeypatch.setattr(open_clip, "create_model", failing)
    with pytest.raises(RuntimeError, match="could not download.*no route to host"):
        ClipEmbedder(
            ClipConfig(model_name="ViT-S-32", pretrained="laion400m_e32", cache_dir=str(tmp_path), download=True)
        )
    with pytest.raises(ValueError, match="file path"):
        download_tag(ClipConfig(pretrained=str(tmp_path / "w.pt"), download=True))
