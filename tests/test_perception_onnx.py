"""onnxruntime graphs: equal to torch, cached robustly (corrupt files re-exported), deterministic, thread settings."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

pytest.importorskip("onnxruntime")

from o2vmap.perception import make_embedder, make_segmenter  # noqa: E402
from o2vmap.perception.mobilesam import get_mobile_sam  # noqa: E402
from o2vmap.perception.onnx_encoder import OnnxImageEncoder  # noqa: E402
from o2vmap.perception.onnx_model import OnnxModel, clear_sessions, file_sha256, is_intact  # noqa: E402
from o2vmap.perception.sam_decoder import decode_shared  # noqa: E402
from o2vmap.perception.sam_onnx import OnnxSharedDecoder  # noqa: E402
from o2vmap.perception.threads import resolve_threads, session_options  # noqa: E402


class _Tiny(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.fc = nn.Linear(6, 4)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.fc(x)) * x.shape[1]


def _tiny(cache: Path, threads: int = 1, int8: bool = False) -> OnnxModel:
    torch.manual_seed(0)
    return OnnxModel(
        _Tiny(),
        "tiny",
        (torch.zeros(3, 6),),
        ("x",),
        ("y",),
        {"x": {0: "n"}, "y": {0: "n"}},
        cache_dir=cache,
        threads=threads,
        int8=int8,
    )


@pytest.fixture(scope="module")
def sam() -> nn.Module:
    return get_mobile_sam(None, torch.device("cpu"), torch.float32)


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("onnx_cache")


@torch.inference_mode()
def test_onnx_encoder_matches_torch_at_any_size(sam: nn.Module, cache: Path) -> None:
    encoder = OnnxImageEncoder(sam.image_encoder, str(cache))
    g = torch.Generator().manual_seed(0)
    # 1024 x 768 pads in every window stage, 448 x 448 in none, 256 x 320 is small and non-square
    for hw in ((1024, 768), (448, 448), (256, 320)):
        x = torch.randn(1, 3, *hw, generator=g)
        ref = sam.image_encoder(x)
        out = encoder(x)
        assert out.shape == ref.shape
        torch.testing.assert_close(out, ref, atol=1e-4, rtol=1e-4)


@torch.inference_mode()
def test_onnx_decoder_matches_torch_on_any_grid(sam: nn.Module, cache: Path) -> None:
    decoder = OnnxSharedDecoder(sam.mask_decoder, str(cache))
    g = torch.Generator().manual_seed(1)
    pe_full = sam.prompt_encoder.get_dense_pe()
    no_mask = sam.prompt_encoder.no_mask_embed.weight.reshape(1, -1, 1, 1)
    for grid, valid in (((64, 64), (48, 64)), ((48, 64), None), ((20, 15), (20, 12))):
        emb = torch.randn(1, 256, *grid, generator=g) * 0.3
        pe = pe_full[:, :, : grid[0], : grid[1]].contiguous()
        dense = no_mask.expand(1, -1, *grid).contiguous()
        points = torch.rand(6, 1, 2, generator=g) * 500
        sparse, _ = sam.prompt_encoder(points=(points, torch.ones(6, 1, dtype=torch.int64)), boxes=None, masks=None)
        for multimask in (True, False):
            ref, ref_iou = decode_shared(sam.mask_decoder, emb, pe, sparse, dense, multimask, valid)
            out, iou = decoder(emb, pe, sparse, dense, multimask, valid)
            assert out.shape == ref.shape
            torch.testing.assert_close(out, ref, atol=2e-3, rtol=1e-4)
            torch.testing.assert_close(iou, ref_iou, atol=1e-4, rtol=1e-4)


@torch.inference_mode()
def test_int8_graphs_stay_close_to_float(sam: nn.Module, cache: Path) -> None:
    g = torch.Generator().manual_seed(2)
    x = torch.randn(1, 3, 512, 384, generator=g)
    ref = OnnxImageEncoder(sam.image_encoder, str(cache))(x)
    quant = OnnxImageEncoder(sam.image_encoder, str(cache), int8=True)
    assert "int8" in quant.path.name and is_intact(quant.path)
    out = quant(x)
    rel = float((out - ref).norm() / ref.norm())
    assert 0 < rel < 0.15, rel  # quantised (not the float graph), and close
    emb = torch.randn(1, 256, 32, 24, generator=g) * 0.3
    pe = sam.prompt_encoder.get_dense_pe()[:, :, :32, :24].contiguous()
    dense = sam.prompt_encoder.no_mask_embed.weight.reshape(1, -1, 1, 1).expand(1, -1, 32, 24).contiguous()
    points = torch.rand(8, 1, 2, generator=g) * 380
    sparse, _ = sam.prompt_encoder(points=(points, torch.ones(8, 1, dtype=torch.int64)), boxes=None, masks=None)
    ref_masks, _ = OnnxSharedDecoder(sam.mask_decoder, str(cache))(emb, pe, sparse, dense, True)
    masks, _ = OnnxSharedDecoder(sam.mask_decoder, str(cache), int8=True)(emb, pe, sparse, dense, True)
    agree = float(((masks > 0) == (ref_masks > 0)).float().mean())
    assert agree >= 0.98, agree


def test_export_is_deterministic(tmp_path: Path, sam: nn.Module) -> None:
    a = OnnxSharedDecoder(sam.mask_decoder, str(tmp_path / "a")).path
    b = OnnxSharedDecoder(sam.mask_decoder, str(tmp_path / "b")).path
    assert a.name == b.name and a.read_bytes() == b.read_bytes()
    t1, t2 = _tiny(tmp_path / "c").path, _tiny(tmp_path / "d").path
    assert t1.read_bytes() == t2.read_bytes()


@pytest.mark.parametrize("damage", ["garbage", "truncated", "no_sidecar", "garbage_with_matching_sidecar"])
def test_damaged_cache_file_is_exported_again(tmp_path: Path, damage: str, caplog: pytest.LogCaptureFixture) -> None:
    model = _tiny(tmp_path)
    path, good = model.path, model.path.read_bytes()
    x = np.random.default_rng(0).standard_normal((5, 6)).astype(np.float32)
    (expected,) = model(x)
    side = path.with_name(path.name + ".sha256")
    if damage == "garbage":
        path.write_bytes(b"not an onnx graph")
    elif damage == "truncated":
        path.write_bytes(good[: len(good) // 2])
    elif damage == "no_sidecar":
        side.unlink()
    else:
        path.write_bytes(b"not an onnx graph")
        side.write_text(file_sha256(path) + "\n")
    clear_sessions()
    with caplog.at_level(logging.WARNING, logger="o2vmap.perception.onnx_model"):
        again = _tiny(tmp_path)
    (out,) = again(x)
    np.testing.assert_allclose(out, expected, rtol=1e-6)
    assert path.read_bytes() == good and is_intact(path)
    assert "exporting it again" in caplog.text
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary files left


def test_unwritable_cache_falls_back_to_torch(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    clear_sessions()
    with caplog.at_level(logging.WARNING):
        seg = make_segmenter("mobilesam", onnx_cache_dir=str(blocker / "onnx"))
    assert seg.encoder_backend == "torch" and seg.decoder_backend == "torch"
    assert "unavailable" in caplog.text
    with pytest.raises(OSError):
        make_segmenter("mobilesam", encoder_backend="onnxruntime", onnx_cache_dir=str(blocker / "onnx"))


def test_thread_settings_are_applied_and_reported(tmp_path: Path) -> None:
    model = _tiny(tmp_path, threads=2)
    assert model.threads() == {"intra_op": 2, "inter_op": 1, "spinning": False}
    options = session_options(3)
    assert options.intra_op_num_threads == 3 and options.inter_op_num_threads == 1
    assert options.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    seg = make_segmenter("mobilesam", threads=2)
    report = seg.threads()
    assert report["encoder"] == {"backend": "onnxruntime", "intra_op": 2, "inter_op": 1, "spinning": False}
    assert report["decoder"] == {"backend": "onnxruntime", "intra_op": 2, "inter_op": 1, "spinning": False}
    assert report["torch"]["intra_op"] == torch.get_num_threads()
    conse = make_embedder("conse", threads=2)
    assert conse.threads()["classifier"] == {"backend": "onnxruntime", "intra_op": 2, "inter_op": 1, "spinning": False}
    assert make_embedder("conse", backend="torch").threads()["classifier"]["backend"] == "torch"
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert resolve_threads(None) == 1  # None follows torch's setting (the mapper's num_threads)
    finally:
        torch.set_num_threads(before)


def test_bad_onnx_settings_are_named() -> None:
    with pytest.raises(ValueError, match="threads"):
        resolve_threads(0)
    with pytest.raises(TypeError, match="threads"):
        resolve_threads(1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="threads"):
        make_segmenter("mobilesam", threads=0)
    with pytest.raises(ValueError, match="encoder_backend"):
        make_segmenter("mobilesam", encoder_backend="tensorrt")
    with pytest.raises(ValueError, match="encoder_int8"):
        make_segmenter("mobilesam", encoder_backend="torch", encoder_int8=True)
    with pytest.raises(ValueError, match="decoder_int8"):
        make_segmenter("mobilesam", decoder_backend="torch", decoder_int8=True)
    with pytest.raises(ValueError, match="encoder_size"):
        make_segmenter("mobilesam", encoder_size=500)
    with pytest.raises(ValueError, match="encoder_size"):  # a ConfigError: the typed settings name the key
        make_segmenter("mobilesam", encoder_size="1024")
    with pytest.raises(ValueError, match="backend"):
        make_embedder("conse", backend="tensorrt")
    with pytest.raises(ValueError, match="inputs"):
        _tiny_inputs_mismatch()


def _tiny_inputs_mismatch() -> None:
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        _tiny(Path(folder))(np.zeros((2, 6), np.float32), np.zeros((2, 6), np.float32))
