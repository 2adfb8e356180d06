"""The previous shared-image SAM decoder (before the image-side algebra of ``perception/sam_decoder.py``).

Only the first transformer layer's image-side projections are shared across prompts; every later layer runs
segment-anything's own ``TwoWayAttentionBlock``/``Attention`` per prompt, and the masks are upscaled with the
decoder's transposed convolutions over the whole (padded) token grid. Tests compare the fast decoder with it and
with ``MaskDecoder.forward``; ``o2vmap bench perception`` runs it (exported to onnxruntime, as the previous
default did) as the "before" of its speed ratios.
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
    attn = (q @ k.transpose(-2, -1)) / math.sqrt(q.shape[-1])
    return attn.softmax(dim=-1) @ v


def decode_shared_previous(
    decoder: nn.Module,
    image_embeddings: torch.Tensor,
    image_pe: torch.Tensor,
    sparse_prompt_embeddings: torch.Tensor,
    dense_prompt_embedding: torch.Tensor,
    multimask_output: bool | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Masks and IoU predictions of B prompts on one image, as ``MaskDecoder.forward`` (previous formulation).

    Args:
        decoder: A segment-anything ``MaskDecoder`` (with a ``TwoWayTransformer``).
        image_embeddings: ``(1, C, h, w)``.
        image_pe: ``(1, C, h, w)`` dense positional encoding.
        sparse_prompt_embeddings: ``(B, T, C)`` point/box prompt embeddings.
        dense_prompt_embedding: ``(1, C, h, w)`` (or ``(B, ...)`` with identical rows) no-mask embedding.
        multimask_output: The 3 multimask outputs (True), the single-mask output (False) or all 4 (None).

    Returns:
        Low-resolution mask logits ``(B, K, 4h, 4w)`` and IoU predictions ``(B, K)``, K = 3, 1 or 4.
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
    # image -> token, image-side queries computed once
    att = first.cross_attn_image_to_token
    q = _heads(att.q_proj(keys + key_pe), heads)
    k = _heads(att.k_proj(queries + query_pe), heads)
    v = _heads(att.v_proj(queries), heads)
    keys = first.norm4(keys + att.out_proj(_merge(_attend(q, k, v))))  # (B, N, C) from here on

    for layer in tf.layers[1:]:
        queries, keys = layer(queries=queries, keys=keys, query_pe=query_pe, key_pe=key_pe)
    q = queries + query_pe
    k = keys + key_pe
    queries = tf.norm_final_attn(queries + tf.final_attn_token_to_image(q=q, k=k, v=keys))

    iou_token_out = queries[:, 0, :]
    mask_tokens_out = queries[:, 1 : 1 + decoder.num_mask_tokens, :]
    upscaled = decoder.output_upscaling(keys.transpose(1, 2).reshape(bsz, c, h, w))
    hyper_in = torch.stack(
        [mlp(mask_tokens_out[:, i, :]) for i, mlp in enumerate(decoder.output_hypernetworks_mlps)], dim=1
    )
    b, cu, hu, wu = upscaled.shape
    masks = (hyper_in @ upscaled.view(b, cu, hu * wu)).view(b, -1, hu, wu)
    iou_pred = decoder.iou_prediction_head(iou_token_out)
    if multimask_output is None:
        return masks, iou_pred
    sl = slice(1, None) if multimask_output else slice(0, 1)
    return masks[:, sl], iou_pred[:, sl]
