"""The paper's Table II alternatives to the VL-adapter, at the same three fusion points.

`backbone.fusion` picks one:

- ``vl_adapter`` (default): the paper's bi-directional adapter (`vl_adapter.VLAdapter`);
  ``backbone.forward_layers=false`` removes its forward layers ("w/o FL").
- ``none``: no fusion inside the backbone; the decoder alone is trained on the frozen CLIP.
- ``bridger``: ETRIS's Bridger (Xu et al., ICCV 2023; kkakkkka/ETRIS `model/bridger.py`), the
  paper's baseline: the same zoom-in / zoom-out convolutions and 512<->64 text projections as
  the adapter, but two post-norm interactors per stage (self-attention, cross-attention to the
  other modality, FFN 128) instead of one joint self-attention, the inter-stage LayerNorm only
  from the second stage on, the previous stage's *pre*-interaction tokens carried, and no
  forward layers. On ViT, as ETRIS: 1x1 conv + BatchNorm + ReLU zooms on the patch grid (the
  class token untouched) and multiplicative cross-attention (x * MHA(x, m, m)).
  Counts: 1,942,080 (RN50 / RN101) and 598,592 (ViT-B/16), as ETRIS builds them.
- ``pwam``: LAVT's pixel-word attention module (Yang et al., CVPR 2022; yz93/LAVT-RIS
  `lib/backbone.py`): one-directional (language into vision), on each fused stage's visual
  features at their own width, with LAVT's language gate (x + tanh-gate(F) * F). The language
  is the finished sentence (the text tower's output after its final LayerNorm, as LAVT reads
  BERT's last layer). Deviations: the stage's level handed to our decoder is the gated sum that
  continues into the next CLIP stage (LAVT hands its decoder F itself); on ViT the class token
  is fused like every other token; LAVT's GELU/InstanceNorm layout is kept.

None of the alternatives fuses depth (neither ETRIS nor LAVT has a depth stream): with
``task.model.depth=true`` they refuse before any weights are built.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .attention import Attention
from .vl_adapter import VLAdapter, _scale_conv, init_like_release

FUSION_CHOICES = ("vl_adapter", "none", "bridger", "pwam")


def check_fusion(fusion: str, forward_layers: bool, use_depth: bool) -> None:
    """Refuse an unknown or impossible combination before anything is built."""
    if fusion not in FUSION_CHOICES:
        raise ValueError(f"unknown backbone.fusion={fusion!r}; choose one of {list(FUSION_CHOICES)}")
    if fusion != "vl_adapter" and not forward_layers:
        raise ValueError(f"backbone.forward_layers=false removes the VL-adapter's forward layers; backbone.fusion={fusion} "
                         "has none to remove")
    if use_depth and fusion != "vl_adapter":
        raise ValueError(f"backbone.fusion={fusion} fuses no depth (only the VL-adapter has a depth stream): "
                         "set task.model.depth=false, or use backbone.fusion=vl_adapter")


class NoFusion(nn.Module):
    """Decoder only: the frozen towers run untouched."""

    use_depth = False

    def __init__(self, use_depth: bool = False, **_):
        super().__init__()

    def fuse(self, stage, vis, txt, depth, prev, pad_mask=None, language=None):
        return vis, txt, None, None

    def final_visual(self, prev, grid):
        return None

    def final_text(self, prev):
        return None


class Interactor(nn.Module):
    """ETRIS's interactor (post-norm): self-attention, cross-attention to `m`, FFN."""

    def __init__(self, dim: int, heads: int, ffn_dim: int = 128, dropout: float = 0.1):
        super().__init__()
        self.self_attn = Attention(dim, heads, dropout=dropout, batch_first=True)
        self.cross_attn = Attention(dim, heads, dropout=dropout, batch_first=True)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_dim), nn.ReLU(), nn.Dropout(dropout), nn.Linear(ffn_dim, dim))
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(dim), nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        x = self.norm1(x + self.drop(self.self_attn(x, x, x, need_weights=False)[0]))
        x = self.norm2(x + self.drop(self.cross_attn(x, m, m, need_weights=False)[0]))
        return self.norm3(x + self.drop(self.ffn(x)))


class MultiplicativeInteractor(nn.Module):
    """ETRIS's ViT interactor: x * MHA(q=x, k=m, v=m), no residual, norm or FFN."""

    def __init__(self, dim: int, heads: int, **_):
        super().__init__()
        self.attn = Attention(dim, heads, batch_first=True)

    def forward(self, x: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        return x * self.attn(x, m, m, need_weights=False)[0]


def _conv_bn_relu(c_in: int, c_out: int, transposed: bool) -> nn.Module:
    conv = (nn.ConvTranspose2d if transposed else nn.Conv2d)(c_in, c_out, 1, bias=False)
    return nn.Sequential(conv, nn.BatchNorm2d(c_out), nn.ReLU())


class Bridger(nn.Module):
    """ETRIS's Bridger at the three fusion points (see the module docstring)."""

    def __init__(self, kind: str, visual_dims: list[int], visual_strides: list[int], text_dim: int, dim: int = 64,
                 heads: int = 4, ffn_dim: int = 128, dropout: float = 0.1, grid_stride: int = 16,
                 use_depth: bool = False, **_):
        super().__init__()
        self.kind, self.dim = kind, dim
        self.use_depth = False
        n = len(visual_dims)
        if kind == "resnet":
            shifts = [int(math.log2(grid_stride / s)) for s in visual_strides]
            self.visual_down = nn.ModuleList(_scale_conv(c, dim, sh) for c, sh in zip(visual_dims, shifts))
            self.visual_up = nn.ModuleList(_scale_conv(dim, c, -sh) for c, sh in zip(visual_dims, shifts))
            make = Interactor
        else:  # ETRIS swaps conv and transposed conv at the last stage (both 1x1, the same map)
            self.visual_down = nn.ModuleList(_conv_bn_relu(c, dim, transposed=i == n - 1) for i, c in enumerate(visual_dims))
            self.visual_up = nn.ModuleList(_conv_bn_relu(dim, c, transposed=i != n - 1) for i, c in enumerate(visual_dims))
            make = MultiplicativeInteractor
        self.text_down = nn.ModuleList(nn.Linear(text_dim, dim) for _ in range(n))
        self.text_up = nn.ModuleList(nn.Linear(dim, text_dim) for _ in range(n))
        self.visual_norm = nn.ModuleList(nn.LayerNorm(dim) for _ in range(n - 1))
        self.text_norm = nn.ModuleList(nn.LayerNorm(dim) for _ in range(n - 1))
        self.to_visual = nn.ModuleList(make(dim, heads, ffn_dim=ffn_dim, dropout=dropout) for _ in range(n))
        self.to_text = nn.ModuleList(make(dim, heads, ffn_dim=ffn_dim, dropout=dropout) for _ in range(n))
        init_like_release(self)

    def _grid(self, vis: torch.Tensor) -> tuple[torch.Tensor, tuple[int, int]]:
        if self.kind == "resnet":
            return vis, vis.shape[-2:]
        side = int(round((vis.shape[1] - 1) ** 0.5))  # patch tokens, the class token left out
        return vis[:, 1:].transpose(1, 2).reshape(vis.shape[0], -1, side, side), (side, side)

    def fuse(self, stage, vis, txt, depth, prev, pad_mask=None, language=None):
        grid_in, _ = self._grid(vis)
        v = self.visual_down[stage](grid_in)
        b, c, h, w = v.shape
        v = v.flatten(2).transpose(1, 2)
        t = self.text_down[stage](txt)
        if prev is not None:
            v = self.visual_norm[stage - 1](v + prev[0])
            t = self.text_norm[stage - 1](t + prev[1])
        carried = (v, t, None)  # ETRIS carries the tokens from before the interaction
        v, t = self.to_visual[stage](v, t), self.to_text[stage](t, v)
        up = self.visual_up[stage](v.transpose(1, 2).reshape(b, c, h, w))
        if self.kind == "resnet":
            vis = vis + up
        else:
            vis = torch.cat([vis[:, :1], vis[:, 1:] + up.flatten(2).transpose(1, 2)], dim=1)
        return vis, txt + self.text_up[stage](t), carried, (h, w)

    def final_visual(self, prev, grid):
        return None

    def final_text(self, prev):
        return None


class PixelWordAttention(nn.Module):
    """LAVT's spatial image-language attention: pixels query the words (padding masked)."""

    def __init__(self, v_in: int, l_in: int, key: int, value: int, out: int, heads: int = 1):
        super().__init__()
        self.key, self.value, self.heads = key, value, heads
        self.query = nn.Sequential(nn.Conv1d(v_in, key, 1), nn.InstanceNorm1d(key))
        self.key_proj = nn.Conv1d(l_in, key, 1)
        self.value_proj = nn.Conv1d(l_in, value, 1)
        self.out = nn.Sequential(nn.Conv1d(value, out, 1), nn.InstanceNorm1d(out))

    def forward(self, x: torch.Tensor, lang: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
        """x (B, N_v, C_v); lang (B, C_l, N_l); keep (B, 1, N_l), 1 on words, 0 on padding."""
        b, n_v, _ = x.shape
        n_l, h = lang.shape[-1], self.heads
        q = self.query(x.transpose(1, 2)).transpose(1, 2)  # (B, N_v, key)
        k = self.key_proj(lang) * keep
        v = self.value_proj(lang) * keep
        q = q.reshape(b, n_v, h, self.key // h).transpose(1, 2)  # (B, h, N_v, key/h)
        k = k.reshape(b, h, self.key // h, n_l)
        v = v.reshape(b, h, self.value // h, n_l)
        attn = (q @ k) * self.key ** -0.5  # LAVT scales by the whole key width
        attn = (attn + (1e4 * keep.unsqueeze(1) - 1e4)).softmax(dim=-1)  # padding: -1e4
        out = (attn @ v.transpose(2, 3)).transpose(1, 2).reshape(b, n_v, self.value)
        return self.out(out.transpose(1, 2)).transpose(1, 2)


class PWAM(nn.Module):
    """LAVT's pixel-word attention module: F = project(vis(x) * attend(x, words))."""

    def __init__(self, dim: int, l_in: int, heads: int = 1, dropout: float = 0.0):
        super().__init__()
        self.vis_project = nn.Sequential(nn.Conv1d(dim, dim, 1), nn.GELU(), nn.Dropout(dropout))
        self.attention = PixelWordAttention(dim, l_in, dim, dim, dim, heads)
        self.project_mm = nn.Sequential(nn.Conv1d(dim, dim, 1), nn.GELU(), nn.Dropout(dropout))

    def forward(self, x: torch.Tensor, lang: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
        vis = self.vis_project(x.transpose(1, 2))
        lan = self.attention(x, lang, keep).transpose(1, 2)
        return self.project_mm(vis * lan).transpose(1, 2)


class PWAMFusion(nn.Module):
    """LAVT's PWAM and language gate at each fusion point (see the module docstring)."""

    language_first = True  # reads the finished sentence at every fusion point

    def __init__(self, kind: str, visual_dims: list[int], text_dim: int, use_depth: bool = False, **_):
        super().__init__()
        self.kind = kind
        self.use_depth = False
        self.pwam = nn.ModuleList(PWAM(c, text_dim) for c in visual_dims)
        self.gate = nn.ModuleList(
            nn.Sequential(nn.Linear(c, c, bias=False), nn.ReLU(), nn.Linear(c, c, bias=False), nn.Tanh()) for c in visual_dims
        )
        for g in self.gate:  # LAVT: truncated normal (0.02) on the gate's linear layers
            for m in g:
                if isinstance(m, nn.Linear):
                    nn.init.trunc_normal_(m.weight, std=0.02)

    def fuse(self, stage, vis, txt, depth, prev, pad_mask=None, language=None):
        if language is None:
            raise RuntimeError("PWAM fuses the finished sentence: the backbone must pass `language`")
        keep = (~pad_mask).to(vis.dtype)[:, None, :] if pad_mask is not None else vis.new_ones(language.shape[0], 1, language.shape[1])
        lang = language.transpose(1, 2).to(vis.dtype)
        if self.kind == "resnet":
            b, c, h, w = vis.shape
            x = vis.flatten(2).transpose(1, 2)
        else:
            x = vis
        f = self.pwam[stage](x, lang, keep)
        x = x + self.gate[stage](f) * f
        if self.kind == "resnet":
            x = x.transpose(1, 2).reshape(b, c, h, w)
        return x, txt, None, None

    def final_visual(self, prev, grid):
        return None

    def final_text(self, prev):
        return None


FUSIONS: dict[str, type[nn.Module]] = {"vl_adapter": VLAdapter, "none": NoFusion, "bridger": Bridger, "pwam": PWAMFusion}

__all__ = ["FUSIONS", "FUSION_CHOICES", "check_fusion", "Bridger", "PWAMFusion", "NoFusion"]
