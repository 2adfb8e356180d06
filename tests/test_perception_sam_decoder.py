"""The fast shared-image SAM decoder against segment-anything's modules and the previous formulation."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("segment_anything")
from segment_anything.modeling import MaskDecoder, TwoWayTransformer  # noqa: E402

from o2vmap.perception.sam_decoder import (  # noqa: E402
    _image_to_tokens,
    _tokens_to_image,
    _two_way_block,
    decode_shared,
    upscale_channels_last,
)
from o2vmap.reference.sam_decoder import decode_shared_previous  # noqa: E402

C = 64  # a small decoder with SAM's structure (8 heads, attention downsample 2, 4 mask tokens)


@pytest.fixture(scope="module")
def decoder() -> MaskDecoder:
    torch.manual_seed(0)
    d = MaskDecoder(
        num_multimask_outputs=3,
        transformer=TwoWayTransformer(depth=2, embedding_dim=C, mlp_dim=128, num_heads=8),
        transformer_dim=C,
        iou_head_depth=3,
        iou_head_hidden_dim=C,
    )
    with torch.no_grad():  # move every parameter off its init (layer norms at 1/0, zero biases)
        for p in d.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return d.eval()


def _inputs(batch: int, h: int, w: int, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    emb = torch.randn(1, C, h, w, generator=g)
    pe = torch.randn(1, C, h, w, generator=g)
    sparse = torch.randn(batch, 2, C, generator=g)
    dense = torch.randn(1, C, 1, 1, generator=g).expand(1, C, h, w)
    return emb, pe, sparse, dense


@torch.inference_mode()
def test_attention_algebra_matches_segment_anything_attention(decoder: MaskDecoder) -> None:
    g = torch.Generator().manual_seed(2)
    layer = decoder.transformer.layers[1]
    tokens = torch.randn(3, 7, C, generator=g)
    image = torch.randn(3, 50, C, generator=g)
    values = torch.randn(3, 50, C, generator=g)
    att = layer.cross_attn_token_to_image
    torch.testing.assert_close(_tokens_to_image(att, tokens, image, values), att(q=tokens, k=image, v=values))
    att = layer.cross_attn_image_to_token
    torch.testing.assert_close(_image_to_tokens(att, image, tokens, tokens), att(q=image, k=tokens, v=tokens))
    shared = image[:1]  # image side shared by all prompts, token side per prompt (the first layer)
    ref = att(q=shared.expand(3, -1, -1), k=tokens, v=tokens)
    torch.testing.assert_close(_image_to_tokens(att, shared, tokens, tokens), ref)


@torch.inference_mode()
def test_two_way_block_matches_segment_anything_block(decoder: MaskDecoder) -> None:
    g = torch.Generator().manual_seed(3)
    queries, query_pe = torch.randn(2, 7, C, generator=g), torch.randn(2, 7, C, generator=g)
    keys, key_pe = torch.randn(2, 30, C, generator=g), torch.randn(1, 30, C, generator=g)
    for layer in decoder.transformer.layers:  # the first skips the query PE in its self-attention
        ref_q, ref_k = layer(queries=queries, keys=keys, query_pe=query_pe, key_pe=key_pe)
        q, k = _two_way_block(layer, queries, keys, query_pe, key_pe)
        torch.testing.assert_close(q, ref_q)
        torch.testing.assert_close(k, ref_k)


@torch.inference_mode()
def test_channels_last_upscaling_matches_transposed_convolutions(decoder: MaskDecoder) -> None:
    x = torch.randn(2, 5, 7, C, generator=torch.Generator().manual_seed(4))
    ref = decoder.output_upscaling(x.permute(0, 3, 1, 2))  # (2, C/8, 20, 28)
    out = upscale_channels_last(decoder, x)  # (2, 5, 7, 2, 2, 2, 2, C/8): pixel (4i + 2a + c, 4j + 2b + d)
    assert out.shape == (2, 5, 7, 2, 2, 2, 2, C // 8)
    image = out.permute(0, 7, 1, 3, 5, 2, 4, 6).reshape(2, C // 8, 20, 28)
    torch.testing.assert_close(image, ref)


@pytest.mark.parametrize("grid", [(16, 16), (12, 16), (9, 5)])
@torch.inference_mode()
def test_decode_shared_matches_mask_decoder_and_previous(decoder: MaskDecoder, grid: tuple[int, int]) -> None:
    h, w = grid
    emb, pe, sparse, dense = _inputs(5, h, w)
    ref_masks, ref_iou = decoder.predict_masks(emb, pe, sparse, dense.expand(5, -1, -1, -1))  # all 4 outputs
    prev_masks, prev_iou = decode_shared_previous(decoder, emb, pe, sparse, dense, None)
    masks, iou = decode_shared(decoder, emb, pe, sparse, dense, None)
    assert masks.shape == ref_masks.shape == (5, 4, 4 * h, 4 * w)
    for m, i in ((masks, iou), (prev_masks, prev_iou)):
        torch.testing.assert_close(m, ref_masks, atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(i, ref_iou, atol=1e-5, rtol=1e-5)
    for multimask, sl in ((True, slice(1, None)), (False, slice(0, 1))):
        m, i = decode_shared(decoder, emb, pe, sparse, dense, multimask)
        torch.testing.assert_close(m, masks[:, sl])
        torch.testing.assert_close(i, iou[:, sl])


@torch.inference_mode()
def test_valid_region_decoding_equals_the_top_left_of_the_whole_grid(decoder: MaskDecoder) -> None:
    emb, pe, sparse, dense = _inputs(3, 16, 16)
    full, full_iou = decode_shared(decoder, emb, pe, sparse, dense, True)
    part, part_iou = decode_shared(decoder, emb, pe, sparse, dense, True, valid=(12, 9))
    assert part.shape == (3, 3, 48, 36)
    torch.testing.assert_close(part, full[:, :, :48, :36], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(part_iou, full_iou)


def test_decode_shared_rejects_a_batch_of_images(decoder: MaskDecoder) -> None:
    emb, pe, sparse, dense = _inputs(2, 8, 8)
    with pytest.raises(ValueError, match="batch 1"):
        decode_shared(decoder, emb.expand(2, -1, -1, -1), pe, sparse, dense, True)
