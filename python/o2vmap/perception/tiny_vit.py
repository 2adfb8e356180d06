"""TinyViT-5M image encoder of MobileSAM, written here so the shipped checkpoint loads without timm.

Ported from MobileSAM's ``tiny_vit_sam.py`` (TinyViT, Copyright (c) 2022 Microsoft, MIT; MobileSAM,
Apache-2.0), inference only: no drop-path, no gradient checkpointing, no layer-wise learning-rate decay.
Parameter names are unchanged (``patch_embed.seq.0.c``, ``layers.N.blocks.M.attn.attention_biases``, ``neck``
...), so the ``image_encoder.*`` tensors of ``mobile_sam.pt`` load strictly. Input: ``(B, 3, 1024, 1024)``
normalised pixels; output: ``(B, 256, 64, 64)`` image embeddings.

Nothing in the network is tied to the input size: the attention biases are relative positions *within* a
window (7 x 7 or 14 x 14 tokens, windows padded at the bottom/right edges), and there is no absolute position
embedding. The stage resolutions are therefore taken from the input at run time, so the encoder also runs on
smaller or non-square inputs (``(B, 3, H, W)`` -> ``(B, 256, ceil(H / 16), ceil(W / 16))``); at 1024 x 1024
it is the original network operation for operation.
"""

from __future__ import annotations

import itertools

import torch
import torch.nn.functional as F
from torch import nn


class Conv2dBN(nn.Sequential):
    """Convolution without bias followed by batch norm (names ``c`` and ``bn``)."""

    def __init__(self, a: int, b: int, ks: int = 1, stride: int = 1, pad: int = 0, groups: int = 1) -> None:
        super().__init__()
        self.add_module("c", nn.Conv2d(a, b, ks, stride, pad, groups=groups, bias=False))
        self.add_module("bn", nn.BatchNorm2d(b))


class PatchEmbed(nn.Module):
    """Two stride-2 convolutions: 1024 -> 256 resolution."""

    def __init__(self, in_chans: int, embed_dim: int) -> None:
        super().__init__()
        n = embed_dim
        self.seq = nn.Sequential(Conv2dBN(in_chans, n // 2, 3, 2, 1), nn.GELU(), Conv2dBN(n // 2, n, 3, 2, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Embed patches."""
        return self.seq(x)


class MBConv(nn.Module):
    """Inverted-residual convolution block of the first stage."""

    def __init__(self, in_chans: int, out_chans: int, expand_ratio: float) -> None:
        super().__init__()
        hidden = int(in_chans * expand_ratio)
        self.conv1 = Conv2dBN(in_chans, hidden, ks=1)
        self.act1 = nn.GELU()
        self.conv2 = Conv2dBN(hidden, hidden, ks=3, stride=1, pad=1, groups=hidden)
        self.act2 = nn.GELU()
        self.conv3 = Conv2dBN(hidden, out_chans, ks=1)
        self.act3 = nn.GELU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Apply the block."""
        y = self.act1(self.conv1(x))
        y = self.act2(self.conv2(y))
        return self.act3(self.conv3(y) + x)


class PatchMerging(nn.Module):
    """Downsampling between stages (stride 1 into the last, 320-wide stage, as in MobileSAM)."""

    def __init__(self, dim: int, out_dim: int) -> None:
        super().__init__()
        self.act = nn.GELU()
        self.conv1 = Conv2dBN(dim, out_dim, 1, 1, 0)
        stride = 1 if out_dim in (320, 448, 576) else 2
        self.conv2 = Conv2dBN(out_dim, out_dim, 3, stride, 1, groups=out_dim)
        self.conv3 = Conv2dBN(out_dim, out_dim, 1, 1, 0)

    def forward(self, x: torch.Tensor, hw: tuple[int, int]) -> tuple[torch.Tensor, tuple[int, int]]:
        """Merge: ``(B, C, H, W)`` or ``(B, H*W, C)`` tokens of an ``hw`` grid in, ``(B, H'*W', C')`` out."""
        if x.ndim == 3:
            x = x.view(x.shape[0], hw[0], hw[1], -1).permute(0, 3, 1, 2)
        x = self.act(self.conv1(x))
        x = self.act(self.conv2(x))
        x = self.conv3(x)
        return x.flatten(2).transpose(1, 2), (x.shape[2], x.shape[3])


class ConvLayer(nn.Module):
    """First stage: MBConv blocks then patch merging."""

    def __init__(self, dim: int, depth: int, out_dim: int, expand: float) -> None:
        super().__init__()
        self.blocks = nn.ModuleList([MBConv(dim, dim, expand) for _ in range(depth)])
        self.downsample = PatchMerging(dim=dim, out_dim=out_dim)

    def forward(self, x: torch.Tensor, hw: tuple[int, int]) -> tuple[torch.Tensor, tuple[int, int]]:
        """Apply the stage to ``(B, C, H, W)``; returns tokens ``(B, H'*W', C')`` and their grid."""
        for block in self.blocks:
            x = block(x)
        return self.downsample(x, hw)


class Mlp(nn.Module):
    """Pre-norm two-layer MLP."""

    def __init__(self, in_features: int, hidden_features: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(in_features)
        self.fc1 = nn.Linear(in_features, hidden_features)
        self.fc2 = nn.Linear(hidden_features, in_features)
        self.act = nn.GELU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Apply the MLP."""
        return self.fc2(self.act(self.fc1(self.norm(x))))


class Attention(nn.Module):
    """Window attention with learned relative-position biases (LeViT style)."""

    def __init__(self, dim: int, key_dim: int, num_heads: int, resolution: tuple[int, int]) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.scale = key_dim**-0.5
        self.key_dim = key_dim
        self.d = key_dim  # attention ratio 1
        self.dh = self.d * num_heads
        self.norm = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, self.dh + key_dim * num_heads * 2)
        self.proj = nn.Linear(self.dh, dim)
        points = list(itertools.product(range(resolution[0]), range(resolution[1])))
        offsets: dict[tuple[int, int], int] = {}
        idxs = []
        for p1 in points:
            for p2 in points:
                off = (abs(p1[0] - p2[0]), abs(p1[1] - p2[1]))
                idxs.append(offsets.setdefault(off, len(offsets)))
        self.attention_biases = nn.Parameter(torch.zeros(num_heads, len(offsets)))
        n = len(points)
        self.register_buffer("attention_bias_idxs", torch.tensor(idxs).view(n, n), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Attend within windows: ``(B, N, C)`` -> ``(B, N, C)``."""
        b, n, _ = x.shape
        qkv = self.qkv(self.norm(x))
        q, k, v = qkv.view(b, n, self.num_heads, -1).split([self.key_dim, self.key_dim, self.d], dim=3)
        q, k, v = q.permute(0, 2, 1, 3), k.permute(0, 2, 1, 3), v.permute(0, 2, 1, 3)
        bias = self.attention_biases[:, self.attention_bias_idxs].to(q.dtype)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias.unsqueeze(0), scale=self.scale)
        return self.proj(out.transpose(1, 2).reshape(b, n, self.dh))


class TinyViTBlock(nn.Module):
    """Window attention, depthwise local convolution, MLP."""

    def __init__(self, dim: int, num_heads: int, window_size: int, mlp_ratio: float) -> None:
        super().__init__()
        self.window_size = window_size
        self.attn = Attention(dim, dim // num_heads, num_heads, resolution=(window_size, window_size))
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.local_conv = Conv2dBN(dim, dim, ks=3, stride=1, pad=1, groups=dim)

    def forward(self, x: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
        """Apply the block to ``(B, H*W, C)`` tokens of an ``hw`` grid."""
        h, w = hw
        b, length, c = x.shape
        ws = self.window_size
        res = x
        if h == ws and w == ws:
            x = self.attn(x)
        else:
            x = x.view(b, h, w, c)
            pad_b, pad_r = (ws - h % ws) % ws, (ws - w % ws) % ws
            if pad_b or pad_r:
                x = F.pad(x, (0, 0, 0, pad_r, 0, pad_b))
            ph, pw = h + pad_b, w + pad_r
            nh, nw = ph // ws, pw // ws
            x = x.view(b, nh, ws, nw, ws, c).transpose(2, 3).reshape(b * nh * nw, ws * ws, c)
            x = self.attn(x)
            x = x.view(b, nh, nw, ws, ws, c).transpose(2, 3).reshape(b, ph, pw, c)
            if pad_b or pad_r:
                x = x[:, :h, :w].contiguous()
            x = x.view(b, length, c)
        x = res + x
        x = x.transpose(1, 2).reshape(b, c, h, w)
        x = self.local_conv(x).view(b, c, length).transpose(1, 2)
        return x + self.mlp(x)


class BasicLayer(nn.Module):
    """A transformer stage, optionally followed by patch merging."""

    def __init__(
        self, dim: int, depth: int, num_heads: int, window_size: int, mlp_ratio: float, out_dim: int | None
    ) -> None:
        super().__init__()
        self.blocks = nn.ModuleList([TinyViTBlock(dim, num_heads, window_size, mlp_ratio) for _ in range(depth)])
        self.downsample = PatchMerging(dim=dim, out_dim=out_dim) if out_dim is not None else None

    def forward(self, x: torch.Tensor, hw: tuple[int, int]) -> tuple[torch.Tensor, tuple[int, int]]:
        """Apply the stage to ``(B, H*W, C)`` tokens of an ``hw`` grid; returns the tokens and their grid."""
        for block in self.blocks:
            x = block(x, hw)
        return self.downsample(x, hw) if self.downsample is not None else (x, hw)


class LayerNorm2d(nn.Module):
    """Layer norm over the channels of ``(B, C, H, W)``."""

    def __init__(self, num_channels: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(num_channels))
        self.bias = nn.Parameter(torch.zeros(num_channels))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalise channels."""
        u = x.mean(1, keepdim=True)
        s = (x - u).pow(2).mean(1, keepdim=True)
        return self.weight[:, None, None] * ((x - u) / torch.sqrt(s + self.eps)) + self.bias[:, None, None]


class TinyViT(nn.Module):
    """MobileSAM's TinyViT-5M encoder (1024 input, 256 x 64 x 64 output; any input size runs, see above)."""

    def __init__(
        self,
        img_size: int = 1024,
        embed_dims: tuple[int, ...] = (64, 128, 160, 320),
        depths: tuple[int, ...] = (2, 2, 6, 2),
        num_heads: tuple[int, ...] = (2, 4, 5, 10),
        window_sizes: tuple[int, ...] = (7, 7, 14, 7),
        mlp_ratio: float = 4.0,
        mbconv_expand_ratio: float = 4.0,
        num_classes: int = 1000,
    ) -> None:
        super().__init__()
        self.img_size = img_size
        """Side of the square (padded) input SAM's preprocessing resizes images to."""
        self.patch_embed = PatchEmbed(3, embed_dims[0])
        self.layers = nn.ModuleList()
        for i, depth in enumerate(depths):
            out_dim = embed_dims[min(i + 1, len(embed_dims) - 1)]
            if i == 0:
                self.layers.append(ConvLayer(embed_dims[0], depth, out_dim, mbconv_expand_ratio))
            else:
                self.layers.append(
                    BasicLayer(
                        embed_dims[i],
                        depth,
                        num_heads[i],
                        window_sizes[i],
                        mlp_ratio,
                        out_dim if i < len(depths) - 1 else None,
                    )
                )
        # classification head of the TinyViT pre-training: kept for strict loading, unused
        self.norm_head = nn.LayerNorm(embed_dims[-1])
        self.head = nn.Linear(embed_dims[-1], num_classes)
        self.neck = nn.Sequential(
            nn.Conv2d(embed_dims[-1], 256, kernel_size=1, bias=False),
            LayerNorm2d(256),
            nn.Conv2d(256, 256, kernel_size=3, padding=1, bias=False),
            LayerNorm2d(256),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Image embeddings ``(B, 256, H', W')`` of normalised ``(B, 3, H, W)`` images (``H' = ceil(H / 16)``).

        SAM's input is the padded ``(B, 3, 1024, 1024)`` image, giving ``(B, 256, 64, 64)``.
        """
        x = self.patch_embed(x)
        hw = (x.shape[2], x.shape[3])
        for layer in self.layers:
            x, hw = layer(x, hw)
        b, _, c = x.shape
        x = x.view(b, hw[0], hw[1], c).permute(0, 3, 1, 2)
        return self.neck(x)
