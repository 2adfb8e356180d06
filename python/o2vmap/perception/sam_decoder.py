"""SAM mask decoding for many prompts on one image, sharing the per-image work.

segment-anything's ``MaskDecoder`` copies the image embedding and its positional encoding once per prompt and
projects the (identical) image tokens again for each. Here the first transformer layer's image-side
projections (token-to-image keys/values, image-to-token queries) run once and broadcast over the prompts; the
result equals ``MaskDecoder.forward`` up to float rounding (tests compare the two). Only valid when no mask
prompt is given (the dense prompt embedding is then the same for every prompt).
"""

from __future__ import annotations

import math

import torch
from torch import nn


def _heads(x: torch.Tensor, num_heads: int) -> torch.Tensor:
    b, n, c = x.shape
    return x.reshape(b, n, num_heads, c // num_heads).transpose(1, 2)


def _merge(x: torch.Tensor) -> torch.Tensor:
    b, h, n, d = x.shape
    return x.transpose(1, 2).reshape(b, n, h * d)


def _attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Softmax attention on head-split tensors; batch dimensions broadcast."""
    attn = (q @ k.transpose(-2, -1)) / math.sqrt(q.shape[-1])
    return attn.softmax(dim=-1) @ v


def _tokens_to_image(att: nn.Module, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``att(q=q, k=k, v=v)`` for a few tokens ``q`` attending to many per-prompt image tokens ``k``, ``v``.

    The key projection is moved to the query side (``q W_k,h`` per head: T x H rows instead of N keys; its bias
    only shifts each row of logits by a constant, which the softmax ignores) and the value projection after
    the weighted sum (the weights sum to one, so ``sum_n a_n (W v_n + b) = W (sum_n a_n v_n) + b``). Every
    product over the N image tokens then has H x T rows (56) instead of the internal width (128) on each side.

    Args:
        att: A segment-anything ``Attention``.
        q: ``(B, T, C)`` token queries.
        k: ``(B, N, C)`` image keys (before projection).
        v: ``(B, N, C)`` image values (before projection).

    Returns:
        ``(B, T, C)``, as ``att(q=q, k=k, v=v)``.
    """
    heads = att.num_heads
    b, t, c = q.shape
    d = att.internal_dim // heads
    qh = att.q_proj(q).view(b, t, heads, d)
    wk = att.k_proj.weight.view(heads, d, c)
    q_back = torch.einsum("bthd,hdc->bhtc", qh, wk).reshape(b, heads * t, c) / math.sqrt(d)
    attn = (q_back @ k.transpose(1, 2)).softmax(dim=-1)  # (B, H*T, N)
    pooled = (attn @ v).view(b, heads, t, c)  # (B, H, T, C)
    wv = att.v_proj.weight.view(heads, d, c)
    out = torch.einsum("bhtc,hdc->bthd", pooled, wv) + att.v_proj.bias.view(heads, d)
    return att.out_proj(out.reshape(b, t, heads * d))


def _image_to_tokens(att: nn.Module, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``att(q=q, k=k, v=v)`` for many image queries ``q`` attending to a few per-prompt tokens ``k``, ``v``.

    The query projection is moved to the key side (``W_q,h^T k``: H x T columns) and the output projection
    into the values (``v W_out,h``), so the products over the N image tokens are ``(N, C) x (C, H T)`` and
    ``(N, H T) x (H T, C)`` with H x T = 56 instead of two projections of width 128, and the attention weights
    come out in the ``(N, H, T)`` layout the softmax and the output product need (no transposes).

    Args:
        att: A segment-anything ``Attention``.
        q: ``(B, N, C)`` or ``(1, N, C)`` image queries (before projection).
        k: ``(B, T, C)`` token keys (before projection).
        v: ``(B, T, C)`` token values (before projection).

    Returns:
        ``(B, N, C)``, as ``att(q=q, k=k, v=v)``.
    """
    heads = att.num_heads
    b, t, c = k.shape
    d = att.internal_dim // heads
    scale = 1.0 / math.sqrt(d)
    kh = att.k_proj(k).view(b, t, heads, d)
    wq = att.q_proj.weight.view(heads, d, c)
    k_back = torch.einsum("bthd,hdc->bcht", kh, wq).reshape(b, c, heads * t) * scale
    k_bias = torch.einsum("bthd,hd->bht", kh, att.q_proj.bias.view(heads, d)).reshape(b, 1, heads * t) * scale
    logits = q @ k_back + k_bias  # (B, N, H*T)
    n = logits.shape[1]
    attn = logits.view(b, n, heads, t).softmax(dim=-1).view(b, n, heads * t)
    vh = att.v_proj(v).view(b, t, heads, d)
    wo = att.out_proj.weight.view(c, heads, d)
    # each head's weights sum to one, so the output bias folds into the values (bias / H per head)
    v_out = torch.einsum("bthd,chd->bhtc", vh, wo) + att.out_proj.bias / heads
    return attn @ v_out.reshape(b, heads * t, c)


def _two_way_block(
    layer: nn.Module, queries: torch.Tensor, keys: torch.Tensor, query_pe: torch.Tensor, key_pe: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``TwoWayAttentionBlock.forward`` with per-prompt keys, its image-side attentions as above."""
    if layer.skip_first_layer_pe:
        queries = layer.self_attn(q=queries, k=queries, v=queries)
    else:
        q = queries + query_pe
        queries = queries + layer.self_attn(q=q, k=q, v=queries)
    queries = layer.norm1(queries)
    k = keys + key_pe
    queries = layer.norm2(queries + _tokens_to_image(layer.cross_attn_token_to_image, queries + query_pe, k, keys))
    queries = layer.norm3(queries + layer.mlp(queries))
    attn_out = _image_to_tokens(layer.cross_attn_image_to_token, k, queries + query_pe, queries)
    return queries, layer.norm4(keys + attn_out)


def upscale_channels_last(decoder: nn.Module, keys: torch.Tensor) -> torch.Tensor:
    """``decoder.output_upscaling`` on channels-last tokens, as two matrix products.

    Each of the two stride-2, kernel-2 transposed convolutions maps one input pixel to its own 2 x 2 output
    block (no overlap), so it is a per-pixel linear map ``C -> 4 C'``; the layer norm and GELUs are per pixel.
    Working channels-last keeps every step a plain matrix product over all pixels (no transposes, and int8
    quantisable as a MatMul once exported).

    Args:
        decoder: A segment-anything ``MaskDecoder``.
        keys: ``(B, h, w, C)`` image tokens.

    Returns:
        ``(B, h, w, 2, 2, 2, 2, C // 8)``: output pixel ``(4 i + 2 a + c, 4 j + 2 b + d)`` of token ``(i, j)`` at
        index ``[:, i, j, a, b, c, d]``.
    """
    conv1, norm, act1, conv2, act2 = decoder.output_upscaling
    b, h, w, c = keys.shape
    mid, out = conv1.out_channels, conv2.out_channels
    w1 = conv1.weight.permute(0, 2, 3, 1).reshape(c, 4 * mid)  # (c, (a, b, mid))
    # biases tiled over the 2 x 2 block, so each step is one matrix product plus a row bias (a fused Gemm)
    y = (keys.reshape(b * h * w, c) @ w1 + conv1.bias.repeat(4)).view(b * h * w * 4, mid)
    y = act1(torch.nn.functional.layer_norm(y, (mid,), norm.weight, norm.bias, norm.eps))
    w2 = conv2.weight.permute(0, 2, 3, 1).reshape(mid, 4 * out)
    z = act2(y @ w2 + conv2.bias.repeat(4))
    return z.view(b, h, w, 2, 2, 2, 2, out)


def decode_shared(
    decoder: nn.Module,
    image_embeddings: torch.Tensor,
    image_pe: torch.Tensor,
    sparse_prompt_embeddings: torch.Tensor,
    dense_prompt_embedding: torch.Tensor,
    multimask_output: bool | None,
    valid: tuple[int, int] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Masks and IoU predictions of B prompts on one image, as ``MaskDecoder.forward``.

    Args:
        decoder: A segment-anything ``MaskDecoder`` (with a ``TwoWayTransformer``).
        image_embeddings: ``(1, C, h, w)``.
        image_pe: ``(1, C, h, w)`` dense positional encoding.
        sparse_prompt_embeddings: ``(B, T, C)`` point/box prompt embeddings.
        dense_prompt_embedding: ``(1, C, h, w)`` (or ``(B, ...)`` with identical rows) no-mask embedding.
        multimask_output: The 3 multimask outputs (True), the single-mask output (False) or all 4 (None).
        valid: ``(vh, vw)`` tokens of the image proper (the rest is padding): the logits are computed for these
            only (the upscaling is per token, so they equal the top-left ``4 vh x 4 vw`` of the full logits);
            None: all ``h x w``.

    Returns:
        Low-resolution mask logits ``(B, K, 4 vh, 4 vw)`` and IoU predictions ``(B, K)``, K = 3, 1 or 4.
    """
    if image_embeddings.shape[0] != 1:
        raise ValueError("decode_shared decodes prompts of one image: image_embeddings must have batch 1")
    tf = decoder.transformer
    bsz = sparse_prompt_embeddings.shape[0]
    output_tokens = torch.cat([decoder.iou_token.weight, decoder.mask_tokens.weight], dim=0)
    tokens = torch.cat((output_tokens.unsqueeze(0).expand(bsz, -1, -1), sparse_prompt_embeddings), dim=1)
    src = image_embeddings + dense_prompt_embedding[:1]
    _, c, h, w = src.shape
    keys = src.flatten(2).permute(0, 2, 1)  # (1, N, C), shared
    key_pe = image_pe.flatten(2).permute(0, 2, 1)  # (1, N, C)
    query_pe = tokens
    queries = tokens

    first = tf.layers[0]
    if first.skip_first_layer_pe:
        queries = first.self_attn(q=queries, k=queries, v=queries)
    else:
        q = queries + query_pe
        queries = queries + first.self_attn(q=q, k=q, v=queries)
    queries = first.norm1(queries)
    # token -> image, image side computed once
    att = first.cross_attn_token_to_image
    heads = att.num_heads
    q = _heads(att.q_proj(queries + query_pe), heads)
    k = _heads(att.k_proj(keys + key_pe), heads)
    v = _heads(att.v_proj(keys), heads)
    queries = first.norm2(queries + att.out_proj(_merge(_attend(q, k, v))))
    queries = first.norm3(queries + first.mlp(queries))
    # image -> token: the image side (queries) is shared, the prompt side differs
    keys = first.norm4(
        keys + _image_to_tokens(first.cross_attn_image_to_token, keys + key_pe, queries + query_pe, queries)
    )
    # (B, N, C) from here on
    for layer in tf.layers[1:]:
        queries, keys = _two_way_block(layer, queries, keys, query_pe, key_pe)
    attn_out = _tokens_to_image(tf.final_attn_token_to_image, queries + query_pe, keys + key_pe, keys)
    queries = tf.norm_final_attn(queries + attn_out)

    iou_token_out = queries[:, 0, :]
    mask_tokens_out = queries[:, 1 : 1 + decoder.num_mask_tokens, :]
    vh, vw = (h, w) if valid is None else valid
    grid = keys.view(bsz, h, w, c)[:, :vh, :vw]
    upscaled = upscale_channels_last(decoder, grid)  # (B, vh, vw, 2, 2, 2, 2, C')
    hyper_in = torch.stack(
        [mlp(mask_tokens_out[:, i, :]) for i, mlp in enumerate(decoder.output_hypernetworks_mlps)], dim=1
    )  # (B, K, C')
    cu = upscaled.shape[-1]
    masks = upscaled.reshape(bsz, -1, cu) @ hyper_in.transpose(1, 2)  # (B, vh*vw*16, K)
    kk = masks.shape[-1]
    masks = masks.view(bsz, vh, vw, 2, 2, 2, 2, kk).permute(0, 7, 1, 3, 5, 2, 4, 6).reshape(bsz, kk, 4 * vh, 4 * vw)
    iou_pred = decoder.iou_prediction_head(iou_token_out)
    if multimask_output is None:
        return masks, iou_pred
    sl = slice(1, None) if multimask_output else slice(0, 1)
    return masks[:, sl], iou_pred[:, sl]
