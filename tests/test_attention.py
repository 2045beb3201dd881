"""modules/attention.py: attention computed in fp32 where gradients flow under CPU bf16 autocast."""

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from groundgrasp.modules import attention as attention_module
from groundgrasp.modules.attention import Attention, scaled_dot_product_attention


@pytest.fixture
def kernel_dtypes(monkeypatch):
    """The dtype of q each call of the fused kernel receives (nn.MultiheadAttention looks the
    function up in torch.nn.functional at call time, as our helper does)."""
    seen, real = [], F.scaled_dot_product_attention

    def spy(q, k, v, *args, **kwargs):
        seen.append(q.dtype)
        return real(q, k, v, *args, **kwargs)

    monkeypatch.setattr(F, "scaled_dot_product_attention", spy)
    return seen


def _pair(kdim=None):
    torch.manual_seed(0)
    ref = nn.MultiheadAttention(32, 4, kdim=kdim, vdim=kdim, batch_first=True)
    ours = Attention(32, 4, kdim=kdim, vdim=kdim, batch_first=True)
    ours.load_state_dict(ref.state_dict())
    return ref, ours


@pytest.mark.parametrize("kdim", [None, 24])
def test_same_module_outside_autocast(kdim):
    ref, ours = _pair(kdim)
    assert list(ours.state_dict()) == list(ref.state_dict())
    q = torch.randn(2, 10, 32, requires_grad=True)
    kv = torch.randn(2, 5, kdim or 32)
    pad = torch.tensor([[False] * 5, [False] * 3 + [True] * 2])
    a = ref(q, kv, kv, key_padding_mask=pad, need_weights=False)[0]
    b = ours(q, kv, kv, key_padding_mask=pad, need_weights=False)[0]
    assert torch.equal(a, b)  # fp32: the parent's forward, untouched


def test_fp32_kernel_under_cpu_bf16_autocast_with_gradients(kernel_dtypes):
    ref, ours = _pair()
    x = torch.randn(2, 12, 32, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = ours(x, x, x, need_weights=False)[0]
        slow = ref(x, x, x, need_weights=False)[0]
    assert kernel_dtypes == [torch.float32, torch.bfloat16]  # ours in fp32, the plain module in bf16
    assert out.dtype == slow.dtype == torch.bfloat16  # the same dtype flows on
    exact = ref(x, x, x, need_weights=False)[0]  # fp32 throughout
    assert (out.float() - exact).abs().max() < (slow.float() - exact).abs().max() + 1e-2
    out.float().sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()


def test_inference_keeps_the_bf16_kernel(kernel_dtypes):
    _, ours = _pair()
    x = torch.randn(2, 12, 32)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        ours(x, x, x, need_weights=False)
    assert kernel_dtypes == [torch.bfloat16]  # its forward is as fast or faster in bf16


def test_helper_upcasts_only_where_gradients_flow_in_low_precision(kernel_dtypes):
    q = torch.randn(2, 4, 9, 8, dtype=torch.bfloat16, requires_grad=True)
    out = scaled_dot_product_attention(q, q, q)
    assert out.dtype == torch.bfloat16 and kernel_dtypes == [torch.float32]
    with torch.no_grad():
        scaled_dot_product_attention(q, q, q)
    scaled_dot_product_attention(q.detach().float().requires_grad_(), q.float(), q.float())
    assert kernel_dtypes == [torch.float32, torch.bfloat16, torch.float32]
    assert not attention_module._fp32_backward_wanted(q.float())  # fp32, no autocast: nothing to do


def test_model_attention_modules_are_ours():
    """Every attention of the adapter and decoders is `Attention` (the frozen CLIP's own are open_clip's)."""
    from groundgrasp.modules.decoder import PixelWordsLayer
    from groundgrasp.modules.fusion_variants import Interactor, MultiplicativeInteractor
    from groundgrasp.modules.vl_adapter import VLAdapterBlock

    for m in (PixelWordsLayer(32, 4, 32, 0.0, 24), VLAdapterBlock(32, 4, 32, 0.0), Interactor(32, 4), MultiplicativeInteractor(32, 4)):
        mhas = [x for x in m.modules() if isinstance(x, nn.MultiheadAttention)]
        assert mhas and all(type(x) is Attention for x in mhas)
