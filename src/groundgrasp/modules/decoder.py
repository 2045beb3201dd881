"""The multimodal decoder shared by ETOG and ETRG: pixel-sentence fusion, pixel-words fusion,
and the dynamic-kernel projector. Sizes come from the backbone's shape contract, so one code
path serves ResNet and ViT backbones."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .attention import Attention
from .vl_adapter import BackboneShapes


def conv_bn_relu(c_in: int, c_out: int, kernel: int = 1, padding: int = 0) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, kernel, padding=padding, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(True))


def _to_grid(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bring a map to `size`: bilinear up, average-pool down (the release's FPN resampling)."""
    h, w = x.shape[-2:]
    if (h, w) == tuple(size):
        return x
    if h > size[0]:
        return F.avg_pool2d(x, h // size[0], h // size[0])
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


def coordinate_channels(like: torch.Tensor) -> torch.Tensor:
    """(B, 2, H, W) x and y of each cell of `like`'s grid, in [-1, 1] (left / top = -1)."""
    b, _, h, w = like.shape
    ys = torch.linspace(-1.0, 1.0, h, device=like.device, dtype=like.dtype)
    xs = torch.linspace(-1.0, 1.0, w, device=like.device, dtype=like.dtype)
    grid = torch.stack([xs[None, :].expand(h, w), ys[:, None].expand(h, w)])
    return grid[None].expand(b, -1, -1, -1)


class PixelSentenceFusion(nn.Module):
    """FPN over the three visual levels, each level gated by a projection of the sentence feature.

    `coord_features`: the merge convolution also reads each cell's x and y (CRIS's CoordConv; the
    release's merge, named `coordconv`, reads none). Convolutions and the sentence gates are the
    same at every position, and the decoder's sine positions steer only where attention looks, so
    without them the features reach the translation-equivariant heads carrying no absolute place
    for words like "on the left" to pick."""

    def __init__(self, shapes: BackboneShapes, dim: int = 512, coord_features: bool = False):
        super().__init__()
        self.coord_features = bool(coord_features)
        c2, c3, c4 = (lvl.channels for lvl in shapes.levels)
        self.lateral = nn.ModuleList([conv_bn_relu(c4, dim), conv_bn_relu(c3, dim), conv_bn_relu(c2, dim)])
        self.sentence_proj = nn.ModuleList(nn.Linear(shapes.sentence_dim, dim) for _ in range(3))
        self.smooth = nn.ModuleList(conv_bn_relu(dim, dim, 3, 1) for _ in range(3))
        self.merge = conv_bn_relu(3 * dim + (2 if self.coord_features else 0), dim, 3, 1)

    def forward(self, levels: list[torch.Tensor], sentence: torch.Tensor) -> torch.Tensor:
        x2, x3, x4 = levels
        gates = [proj(sentence)[:, :, None, None] for proj in self.sentence_proj]
        p4 = self.lateral[0](x4) * gates[0]
        p3 = (self.lateral[1](x3) + _to_grid(p4, x3.shape[-2:])) * gates[1]
        p2 = (self.lateral[2](x2) + _to_grid(p3, x2.shape[-2:])) * gates[2]
        grid = p3.shape[-2:]
        f4 = _to_grid(self.smooth[0](p4), grid)
        f3 = self.smooth[1](p3)
        f2 = _to_grid(self.smooth[2](p2), grid)
        parts = [f4, f3, f2, coordinate_channels(f3)] if self.coord_features else [f4, f3, f2]
        return self.merge(torch.cat(parts, dim=1))


def sine_positions_1d(dim: int, length: int) -> torch.Tensor:
    """(length, dim) fixed sine/cosine encodings."""
    pe = torch.zeros(length, dim)
    pos = torch.arange(length, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * -(math.log(10000.0) / dim))
    pe[:, 0::2] = torch.sin(pos * div)
    pe[:, 1::2] = torch.cos(pos * div)
    return pe


def sine_positions_2d(dim: int, height: int, width: int) -> torch.Tensor:
    """(height*width, dim): the first half of the channels encodes x, the second half y."""
    if dim % 4:
        raise ValueError(f"2-D sine positions need a width divisible by 4, got {dim}")
    half = dim // 2
    div = torch.exp(torch.arange(0, half, 2, dtype=torch.float32) * -(math.log(10000.0) / half))
    pe = torch.zeros(dim, height, width)
    xs = torch.arange(width, dtype=torch.float32)[:, None] * div  # (W, half/2)
    ys = torch.arange(height, dtype=torch.float32)[:, None] * div
    pe[0:half:2] = torch.sin(xs).T[:, None, :].expand(-1, height, -1)
    pe[1:half:2] = torch.cos(xs).T[:, None, :].expand(-1, height, -1)
    pe[half::2] = torch.sin(ys).T[:, :, None].expand(-1, -1, width)
    pe[half + 1 :: 2] = torch.cos(ys).T[:, :, None].expand(-1, -1, width)
    return pe.flatten(1).T


class PixelWordsLayer(nn.Module):
    """Post-norm decoder layer: self-attention, cross-attention to words, FFN; each + residual + LN."""

    def __init__(self, dim: int, heads: int, ffn_dim: int, dropout: float, word_dim: int):
        super().__init__()
        self.self_attn = Attention(dim, heads, dropout=dropout, batch_first=True)
        self.cross_attn = Attention(dim, heads, dropout=dropout, kdim=word_dim, vdim=word_dim, batch_first=True)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_dim), nn.ReLU(True), nn.Dropout(dropout), nn.Linear(ffn_dim, dim))
        self.self_attn_norm = nn.LayerNorm(dim)
        self.cross_attn_norm = nn.LayerNorm(dim)
        self.ffn_norm = nn.LayerNorm(dim)
        self.drop1, self.drop2, self.drop3 = nn.Dropout(dropout), nn.Dropout(dropout), nn.Dropout(dropout)

    def forward(self, vis, words, vis_pos, word_pos, pad_mask):
        q = vis + vis_pos
        vis = self.self_attn_norm(vis + self.drop1(self.self_attn(q, q, vis, need_weights=False)[0]))
        attn = self.cross_attn(vis + vis_pos, words + word_pos, words, key_padding_mask=pad_mask, need_weights=False)[0]
        vis = self.cross_attn_norm(vis + self.drop2(attn))
        return self.ffn_norm(vis + self.drop3(self.ffn(vis)))


class PixelWordsDecoder(nn.Module):
    """Transformer decoder from pixels to words; its output is f_c."""

    def __init__(self, word_dim: int, dim: int = 512, layers: int = 3, heads: int = 8, ffn_dim: int = 512, dropout: float = 0.1):
        super().__init__()
        self.layers = nn.ModuleList(PixelWordsLayer(dim, heads, ffn_dim, dropout, word_dim) for _ in range(layers))
        self.norm = nn.LayerNorm(dim)
        self._pos_cache: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}

    def _positions(self, c, h, w, d, length, device, dtype):
        key = (c, h, w, d, length, device, dtype)
        if key not in self._pos_cache:
            self._pos_cache[key] = (
                sine_positions_2d(c, h, w).to(device, dtype),
                sine_positions_1d(d, length).to(device, dtype),
            )
        return self._pos_cache[key]

    def forward(self, vis: torch.Tensor, words: torch.Tensor, pad_mask: torch.Tensor) -> torch.Tensor:
        b, c, h, w = vis.shape
        vis_pos, word_pos = self._positions(c, h, w, words.shape[-1], words.shape[1], vis.device, vis.dtype)
        x = vis.flatten(2).transpose(1, 2)
        for layer in self.layers:
            x = layer(x, words, vis_pos, word_pos.to(words.dtype), pad_mask)
        return self.norm(x).transpose(1, 2).reshape(b, c, h, w)


class DynamicKernelProjector(nn.Module):
    """Visual path to H/4 and a per-sample 3x3 kernel (plus `num_maps` biases) from the sentence.

    With several maps (ETRG-A: mask, quality, width, sin, cos) the last 1x1 conv gives one
    256-channel group per map, the one sentence kernel is shared by all groups and each map has
    its own bias, as in the release.
    """

    def __init__(self, sentence_dim: int, dim: int = 512, kernel: int = 3, num_maps: int = 1):
        super().__init__()
        out = dim // 2
        self.kernel = kernel
        self.num_maps = num_maps
        self.vis = nn.Sequential(
            nn.Upsample(scale_factor=2, mode="bilinear"),
            conv_bn_relu(dim, dim, 3, 1),
            nn.Upsample(scale_factor=2, mode="bilinear"),
            conv_bn_relu(dim, out, 3, 1),
            nn.Conv2d(out, out * num_maps, 1),
        )
        self.txt = nn.Linear(sentence_dim, out * kernel * kernel + num_maps)
        # fast_training: the same convolution as one batched matrix product per sample and a shifted
        # sum of its kernel taps (no copies of the H/4 features; equal up to rounding)
        self.tap_matmul = False

    def _taps(self, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        """The per-sample convolution as (pixels x maps, channels) @ (channels, taps), then the
        taps' products summed at their offsets (zero padding). In channels-last memory the first
        view is free: the grouped convolution below copies the whole H/4 tensor twice."""
        b, cm, h, w = x.shape
        m, k = self.num_maps, self.kernel
        c = cm // m
        pixels = x.permute(0, 2, 3, 1).reshape(b, h * w * m, c)  # (b, pixels x maps, channels)
        products = torch.bmm(pixels, weight.reshape(b, c, k * k).to(pixels.dtype)).view(b, h, w, m, k, k)
        r = k // 2
        products = F.pad(products.permute(0, 3, 4, 5, 1, 2), (r, r, r, r))  # (b, m, ky, kx, h + 2r, w + 2r)
        out = 0
        for ky in range(k):
            for kx in range(k):  # output (y, x) takes tap (ky, kx) of input (y + ky - r, x + kx - r)
                out = out + products[:, :, ky, kx, ky : ky + h, kx : kx + w]
        return out

    def forward(self, fc: torch.Tensor, sentence: torch.Tensor) -> torch.Tensor:
        """(B, num_maps, H/4, W/4) logits."""
        x = self.vis(fc)
        b, cm, h, w = x.shape
        c = cm // self.num_maps
        params = self.txt(sentence)
        weight = params[:, : -self.num_maps].reshape(b, c, self.kernel, self.kernel)
        bias = params[:, -self.num_maps :]
        if self.tap_matmul:
            return self._taps(x, weight) + bias[:, :, None, None]
        # One grouped conv over batch and maps: group (i, m) is sample i's map m with sample i's kernel.
        x = x.reshape(b, self.num_maps, c, h, w).reshape(1, b * self.num_maps * c, h, w)
        weight = weight[:, None].expand(b, self.num_maps, c, self.kernel, self.kernel).reshape(b * self.num_maps, c, self.kernel, self.kernel)
        out = F.conv2d(x, weight, padding=self.kernel // 2, groups=b * self.num_maps)
        return out.reshape(b, self.num_maps, h, w) + bias[:, :, None, None]


def dice_loss(logits: torch.Tensor, target: torch.Tensor, smooth: float = 1e-5) -> torch.Tensor:
    prob = torch.sigmoid(logits).flatten(1)
    target = target.flatten(1)
    dice = 2 * (prob * target).sum(1) / (prob.sum(1) + target.sum(1) + smooth)
    return 1 - dice.mean()
