"""Attention whose backward does not fall off a cliff in bf16 on a CPU.

On CPUs, PyTorch's fused attention kernel (`scaled_dot_product_attention`, the one
nn.MultiheadAttention takes with `need_weights=False`) runs forward + backward 3-9x slower in
bf16 than in fp32 at this library's head widths (8-64), even on CPUs with AMX, while its forward
alone is within 1.5x either way (`benchmarks/bench_training_step_levers.py`, 2-core AMX Xeon,
batch 8: the decoder's 100-pixel x 20-word cross-attention, 8 heads of 8, 17.9 ms in bf16
against 2.2 ms in fp32). In an ETRG-A quickstart step under bf16 autocast those backwards were a
quarter of the step. So where gradients flow, on a CPU, in bf16 or fp16, the attention here is
computed in fp32 and its output cast back: the same dtype flows on, with fp32's rounding inside
the attention. Inference (no gradients) and GPUs keep the kernel as it was.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

_LOW = (torch.bfloat16, torch.float16)


def _fp32_backward_wanted(*tensors: torch.Tensor | None) -> bool:
    """On a CPU, with gradients to compute, and in bf16 / fp16 (the tensors' own, or autocast's)."""
    x = tensors[0]
    if x.device.type != "cpu" or not torch.is_grad_enabled():
        return False
    present = [t for t in tensors if isinstance(t, torch.Tensor)]
    low = any(t.dtype in _LOW for t in present) or (
        torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") in _LOW)
    needs_grad = any(t.requires_grad for t in present)
    return low and needs_grad


def scaled_dot_product_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, **kwargs) -> torch.Tensor:
    """`F.scaled_dot_product_attention`, in fp32 where its bf16 backward would be slow (see the module doc)."""
    if not _fp32_backward_wanted(q, k, v):
        return F.scaled_dot_product_attention(q, k, v, **kwargs)
    with torch.autocast("cpu", enabled=False):
        return F.scaled_dot_product_attention(q.float(), k.float(), v.float(), **kwargs).to(q.dtype)


class Attention(nn.MultiheadAttention):
    """nn.MultiheadAttention (the same parameters, state-dict keys and arithmetic) computed in fp32
    where its bf16 backward would be slow (see the module doc): under CPU bf16 autocast, with
    gradients to compute. Its output has the dtype autocast gives a linear layer (bf16), as before."""

    def forward(self, query, key, value, key_padding_mask=None, need_weights=True, attn_mask=None,
                average_attn_weights=True, is_causal=False):
        if not (torch.is_autocast_enabled("cpu") and _fp32_backward_wanted(query, key, value, self.in_proj_weight,
                                                                            self.q_proj_weight, self.out_proj.weight)):
            return super().forward(query, key, value, key_padding_mask=key_padding_mask, need_weights=need_weights,
                                   attn_mask=attn_mask, average_attn_weights=average_attn_weights, is_causal=is_causal)
        out_dtype = torch.get_autocast_dtype("cpu")
        with torch.autocast("cpu", enabled=False):
            out, weights = super().forward(
                query.float(), key.float(), value.float(), key_padding_mask=key_padding_mask,
                need_weights=need_weights, attn_mask=attn_mask, average_attn_weights=average_attn_weights,
                is_causal=is_causal)
        return out.to(out_dtype), weights
