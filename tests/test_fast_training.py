"""fast_training=true: cheaper dropout / attention kernels and a bf16-stored frozen CLIP."""

import pytest
import torch
from conftest import compose, tiny_train_overrides
from torch import nn

from groundgrasp.modules.attention import Attention
from groundgrasp.modules.fast_training import (
    FastDropout,
    FastDropoutAttention,
    fast_dropout,
    freeze_in_bf16,
    use_fast_training_kernels,
)
from groundgrasp.training.module import GroundingTask
from groundgrasp.training.run import train


def test_fast_dropout_keeps_the_right_share_scaled_and_unbiased():
    torch.manual_seed(0)
    x = torch.ones(1 << 22)
    y = fast_dropout(x, 0.1)
    kept = y != 0
    p = 6554 / 65536  # round(0.1 * 65536) / 65536
    assert abs(kept.float().mean().item() - (1 - p)) < 1e-3
    assert torch.allclose(y[kept], torch.full_like(y[kept], 1 / (1 - p)))
    # every 16-bit slice of the random words is uniform (a plain random_() leaves the top one biased)
    for slot in range(4):
        assert abs(kept[slot::4].float().mean().item() - (1 - p)) < 2e-3
    assert abs(y.mean().item() - 1.0) < 2e-3  # the expectation is kept
    assert fast_dropout(x, 0.0) is x
    assert not fast_dropout(x, 1.0).any()


def test_fast_dropout_follows_the_seed_and_its_gradient_is_the_mask():
    x = torch.randn(3, 5, 7, dtype=torch.bfloat16, requires_grad=True)
    torch.manual_seed(3)
    a = fast_dropout(x, 0.3)
    torch.manual_seed(3)
    b = fast_dropout(x, 0.3)
    assert torch.equal(a, b) and a.dtype == torch.bfloat16 and a.shape == x.shape
    a.float().sum().backward()
    scale = 65536 / (65536 - round(0.3 * 65536))
    expected = (a != 0).to(torch.bfloat16) * scale
    assert torch.allclose(x.grad.float(), expected.float())


@pytest.mark.parametrize("cross", [False, True])
def test_written_out_attention_is_nn_multihead_attention(cross):
    torch.manual_seed(0)
    kdim = 24 if cross else None
    ref = nn.MultiheadAttention(32, 4, dropout=0.1, kdim=kdim, vdim=kdim, batch_first=True).eval()
    fast = FastDropoutAttention(32, 4, dropout=0.1, kdim=kdim, vdim=kdim, batch_first=True)
    fast.load_state_dict(ref.state_dict())
    q = torch.randn(2, 9, 32)
    kv = torch.randn(2, 6, kdim or 32)
    pad = torch.zeros(2, 6, dtype=torch.bool)
    pad[1, 4:] = True  # the second sentence is shorter
    want = ref(q, kv, kv, key_padding_mask=pad, need_weights=False)[0]
    got = fast.attention(q, kv, kv, key_padding_mask=pad, dropout=0.0)
    assert torch.allclose(got, want, atol=1e-5)
    fast.eval()  # eval mode is the parent's forward
    assert torch.allclose(fast(q, kv, kv, key_padding_mask=pad, need_weights=False)[0], want, atol=1e-6)
    fast.train()  # training: attention dropout drops weights, gradients reach the projections
    out = fast(q, kv, kv, key_padding_mask=pad, need_weights=False)[0]
    assert torch.isfinite(out).all() and not torch.allclose(out, want, atol=1e-3)
    out.sum().backward()
    assert fast.out_proj.weight.grad is not None and (fast.in_proj_bias.grad != 0).any()


def tiny_task(fast_training=True, **backbone):
    bb = {"name": "tiny", "weights": None, "image_size": 128, "context_length": 17, **backbone}
    return GroundingTask(model={"task": "res", "backbone": bb, "dim": 64, "decoder_ffn_dim": 64},
                         optimizer={"lr": 1e-3}, fast_training=fast_training)


def test_swapped_kernels_keep_the_state_dict_and_the_outputs():
    torch.manual_seed(0)
    plain = tiny_task(fast_training=False).model.eval()
    reference = {k: v.clone() for k, v in plain.state_dict().items()}
    image, tokens = torch.randn(1, 3, 128, 128), torch.randint(1, 49000, (1, 17))
    with torch.no_grad():
        before = plain(image, tokens).logits
    n = use_fast_training_kernels(plain)
    assert n > 0 and any(isinstance(m, FastDropout) for m in plain.modules())
    assert not any(type(m) in (nn.Dropout, nn.MultiheadAttention, Attention) for m in plain.modules())
    assert plain.projector.tap_matmul
    after = plain.state_dict()
    assert list(after) == list(reference) and all(torch.equal(after[k], reference[k]) for k in reference)
    with torch.no_grad():  # the same outputs up to rounding (the projector's taps sum in another order)
        assert torch.allclose(plain(image, tokens).logits, before, atol=1e-4)


def test_frozen_clip_in_bf16_and_where_it_is_refused():
    model = tiny_task().model
    saved = freeze_in_bf16(model)
    assert saved > 0 and all(p.dtype == torch.bfloat16 for p in model.backbone.clip.parameters())
    assert all(p.dtype == torch.float32 for p in model.parameters() if p.requires_grad)  # what trains stays fp32
    with pytest.raises(ValueError, match="backbone.batchnorm=train"):
        freeze_in_bf16(tiny_task(batchnorm="train").model)
    with pytest.raises(ValueError, match="finetune"):
        freeze_in_bf16(tiny_task(finetune=True).model)


def test_fast_training_run_in_bf16_is_repeatable(synthetic_root, tmp_path, capsys):
    over = tiny_train_overrides(synthetic_root, tmp_path) + ["fast_training=true", "trainer.precision=bf16-mixed",
                                                           "trainer.limit_train_batches=3"]
    runs = []
    for i in range(2):
        metrics, objects = train(compose(over, output_dir=tmp_path / f"out{i}"))
        runs.append(metrics)
        assert all(p.dtype == torch.bfloat16 for p in objects["module"].model.backbone.clip.parameters())
    assert "frozen CLIP stored in bf16" in capsys.readouterr().out
    assert torch.isfinite(torch.tensor(runs[0]["train/loss"]))
    assert runs[0] == runs[1]  # same seed, same numbers


@pytest.mark.parametrize("maps", [1, 5])
@pytest.mark.parametrize("channels_last", [False, True])
def test_projector_taps_equal_the_grouped_convolution(maps, channels_last):
    from groundgrasp.modules.decoder import DynamicKernelProjector

    torch.manual_seed(0)
    projector = DynamicKernelProjector(32, 16, num_maps=maps).eval()
    features, sentence = torch.randn(3, 16, 6, 7), torch.randn(3, 32)
    if channels_last:
        features = features.contiguous(memory_format=torch.channels_last)
    want = projector(features, sentence)
    projector.tap_matmul = True
    got = projector(features, sentence)
    assert got.shape == want.shape == (3, maps, 24, 28)
    assert torch.allclose(got, want, atol=1e-5)
