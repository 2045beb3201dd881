"""`fast_training=true`: the same model trained with cheaper kernels (opt-in, not bit-identical).

Measured on a 2-core CPU (ETOG RN50, 416 px, batch 4, bf16): a third of a training step went to
drawing dropout masks (`bernoulli_`, about 6 ns an element, for the decoder's 676 x 676 attention
maps among others) and to the checks of PyTorch's "safe" softmax, which its attention takes
whenever dropout is on (its fused kernels do not do dropout on CPU). So, while training:

- `fast_dropout` keeps each element with probability 1 - t / 65536, t = round(p * 65536) (p 0.1
  becomes 0.100006), from 16-bit slices of 64-bit random words: a quarter of the generator calls
  (the global torch generator, so a seed still fixes the run);
- `FastDropoutAttention` (nn.MultiheadAttention's subclass, same parameters and state-dict keys)
  computes attention with a plain softmax and `fast_dropout` on its weights in training; in eval
  mode, or without dropout, it is nn.MultiheadAttention's own forward;
- `DynamicKernelProjector` computes its per-sample convolution as a batched matrix product and a
  shifted sum of the kernel's taps (`tap_matmul`): the grouped convolution copied the whole H/4
  feature tensor twice (ETRG-A: 5 x 256 channels at 104 x 104; a step went from 7.6 to 6.4 s);
- the frozen CLIP is stored in bf16 when training in bf16 (`freeze_in_bf16`), instead of being
  cast again by autocast at every use (its fp32 copy was also the bulk of the frozen memory).

Same model, same distributions; a different random stream and rounding, so a run is not
bit-identical to `fast_training=false` with the same seed (the README's quickstart figures were
measured without it).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .attention import Attention
from .decoder import DynamicKernelProjector

_SLICES = 65536  # mask resolution: 16-bit slices


def fast_dropout_mask(x: torch.Tensor, p: float) -> tuple[torch.Tensor, float]:
    """(keep, scale) for dropout of `x`: keep is True with probability 1 - t / 65536, t =
    round(p * 65536), from 16-bit slices of 64-bit random words; scale = 1 / that probability."""
    t = min(max(round(p * _SLICES), 0), _SLICES - 1)
    words = torch.empty((x.numel() + 3) // 4, dtype=torch.int64, device=x.device)
    # the full 64-bit range: random_() alone leaves the top bit 0 (measured), biasing one slice in four
    words.random_(-(2**63), 2**63 - 1)
    slices = words.view(torch.int16)[: x.numel()].view(x.shape)  # uniform on [-32768, 32767]
    return slices >= t - _SLICES // 2, _SLICES / (_SLICES - t)


def fast_dropout(x: torch.Tensor, p: float) -> torch.Tensor:
    """Dropout (zero with probability ~p, scale the rest by 1 / (1 - p)) with `fast_dropout_mask`."""
    t = round(p * _SLICES)
    if t <= 0:
        return x
    if t >= _SLICES:
        return torch.zeros_like(x)
    keep, scale = fast_dropout_mask(x, p)
    return torch.where(keep, x, 0) * scale


class FastDropout(nn.Dropout):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0:
            return x
        return fast_dropout(x, self.p)


class FastDropoutAttention(Attention):
    """nn.MultiheadAttention (as `Attention`) whose training-time attention dropout uses `fast_dropout` (batch-first
    modules without bias_k / add_zero_attn; anything else is the parent's forward)."""

    def forward(self, query, key, value, key_padding_mask=None, need_weights=True, attn_mask=None,
                average_attn_weights=True, is_causal=False):
        if (not self.training or self.dropout == 0 or need_weights or is_causal or not self.batch_first
                or self.bias_k is not None or self.add_zero_attn or query.dim() != 3):
            return super().forward(query, key, value, key_padding_mask=key_padding_mask, need_weights=need_weights,
                                   attn_mask=attn_mask, average_attn_weights=average_attn_weights, is_causal=is_causal)
        return self.attention(query, key, value, key_padding_mask, attn_mask, self.dropout), None

    def attention(self, query, key, value, key_padding_mask=None, attn_mask=None, dropout: float = 0.0):
        """Multi-head attention written out (the parent's arithmetic), with `fast_dropout` on the
        attention weights."""
        e = self.embed_dim
        b_q, b_k, b_v = (None, None, None) if self.in_proj_bias is None else self.in_proj_bias.chunk(3)
        if self._qkv_same_embed_dim:
            w_q, w_k, w_v = self.in_proj_weight.chunk(3)
        else:
            w_q, w_k, w_v = self.q_proj_weight, self.k_proj_weight, self.v_proj_weight
        b, n_q, n_k, h = query.shape[0], query.shape[1], key.shape[1], self.num_heads
        d = e // h
        q = F.linear(query, w_q, b_q).view(b, n_q, h, d).transpose(1, 2)
        k = F.linear(key, w_k, b_k).view(b, n_k, h, d).transpose(1, 2)
        v = F.linear(value, w_v, b_v).view(b, n_k, h, d).transpose(1, 2)
        scores = (q * d**-0.5) @ k.transpose(-2, -1)  # (b, h, n_q, n_k)
        if key_padding_mask is not None:  # True (or -inf) where a key is padding
            pad = key_padding_mask[:, None, None, :]
            scores = scores.masked_fill(pad, float("-inf")) if pad.dtype == torch.bool else scores + pad
        if attn_mask is not None:
            scores = scores.masked_fill(attn_mask, float("-inf")) if attn_mask.dtype == torch.bool else scores + attn_mask
        weights = torch.softmax(scores, dim=-1)
        scale = 1.0
        if round(dropout * _SLICES) > 0:
            keep, scale = fast_dropout_mask(weights, dropout)
            weights = torch.where(keep, weights, 0)  # the 1 / (1 - p) goes on the (smaller) product below
        out = (weights.to(v.dtype) @ v) * scale
        return self.out_proj(out.transpose(1, 2).reshape(b, n_q, e))


def use_fast_training_kernels(model: nn.Module) -> int:
    """Switch a model's nn.Dropout, nn.MultiheadAttention and DynamicKernelProjector modules to
    the fast versions in place (their parameters and state-dict keys stay as they are); returns
    how many."""
    n = 0
    for module in model.modules():
        if type(module) is nn.Dropout:
            module.__class__ = FastDropout
            n += 1
        elif type(module) in (nn.MultiheadAttention, Attention):
            module.__class__ = FastDropoutAttention
            n += 1
        elif isinstance(module, DynamicKernelProjector):
            module.tap_matmul = True
            n += 1
    return n


def freeze_in_bf16(model: nn.Module) -> int:
    """Store the frozen CLIP's floating-point tensors in bf16 (for bf16 training, where autocast
    would cast them at every use anyway); returns the bytes saved. Refused where the CLIP is not
    frozen or its BatchNorm statistics still train (they would accumulate in bf16)."""
    backbone = getattr(model, "backbone", None)
    clip = getattr(backbone, "clip", None)
    if clip is None:
        return 0
    if getattr(backbone, "finetune", False):
        raise ValueError("fast_training keeps the frozen CLIP in bf16; with backbone.finetune=true the CLIP trains: "
                         "use fast_training=false")
    if getattr(backbone, "batchnorm", "frozen") == "train":
        raise ValueError("fast_training keeps the frozen CLIP in bf16, but backbone.batchnorm=train updates its "
                         "BatchNorm statistics: use backbone.batchnorm=frozen or fast_training=false")
    saved = 0
    for t in list(clip.parameters()) + list(clip.buffers()):
        if t.dtype == torch.float32:
            saved += t.numel() * 2
            t.data = t.data.to(torch.bfloat16)
    return saved
