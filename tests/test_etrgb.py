"""ETRG-B (task "rga"): shapes, config rebuild, rotation convention, VPG loss, grasp selection."""

import math
import warnings

import pytest
import torch
from torch import nn

import groundgrasp
from groundgrasp.factory import model_from_config
from groundgrasp.models.etrgb import (
    ETRGB,
    AffordanceOutput,
    canvas_size,
    rotate_maps,
    select_grasp,
    unrotate_maps,
)

SIZE = 64


def _model(depth=True, **kw):
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return groundgrasp.create_model(
            "rga",
            "tiny",
            image_size=SIZE,
            depth=depth,
            depth_weights=None,
            dim=64,
            decoder_ffn_dim=64,
            decoder_heads=4,
            head_channels=(16, 16, 16),
            **kw,
        )


def _inputs(b=2, seed=1):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(b, 3, SIZE, SIZE, generator=g),
        torch.randint(1, 400, (b, 20), generator=g),
        torch.rand(b, 1, SIZE, SIZE, generator=g),
    )


@pytest.mark.parametrize("depth", [True, False])
def test_output_shapes_with_and_without_depth(depth):
    model = _model(depth).eval()
    image, tokens, d = _inputs()
    with torch.no_grad():
        out = model(image, tokens, d if depth else None)
    assert isinstance(out, AffordanceOutput)
    assert out.logits.shape == (2, 6, SIZE, SIZE) and out.fc.shape == (
        2,
        64,
        SIZE // 16,
        SIZE // 16,
    )
    assert out.num_rotations == 6 and ((out.probs > 0) & (out.probs < 1)).all()
    assert torch.allclose(model.angles(), torch.arange(6) * math.pi / 6)
    s = model.parameter_summary()
    assert (s["depth"] > 0) == depth and (model.depth_encoder is None) != depth
    assert (
        s["backbone"] > 0 and s["trainable"] == s["total"] - s["backbone"]
    )  # frozen CLIP not trained
    assert s["trainable"] == s["adapter"] + s["decoder"] + s["depth"]
    assert not any(p.requires_grad for p in model.backbone.clip.parameters())


def test_config_rebuilds_the_same_model():
    model = _model(num_rotations=4, label_radius=2).eval()
    rebuilt = model_from_config(model.config).eval()
    assert type(rebuilt) is ETRGB and rebuilt.config == model.config
    assert rebuilt.num_rotations == 4 and rebuilt.label_radius == 2
    rebuilt.load_state_dict(model.state_dict())
    image, tokens, d = _inputs()
    with torch.no_grad():
        a, b = model(image, tokens, d).logits, rebuilt(image, tokens, d).logits
    assert a.shape == (2, 4, SIZE, SIZE) and torch.equal(a, b)


# -- the rotation convention -------------------------------------------------------------------


def _bar(size, centre, axis_angle, length=13.0, width=3.0):
    """A bright bar whose long axis is at `axis_angle` counter-clockwise on screen from +x (rows
    point down, so its direction vector is (cos, -sin) in (col, row)), anti-aliased."""
    rows, cols = torch.meshgrid(
        torch.arange(size[0], dtype=torch.float32),
        torch.arange(size[1], dtype=torch.float32),
        indexing="ij",
    )
    dx, dy = cols - centre[1], rows - centre[0]
    along = dx * math.cos(axis_angle) - dy * math.sin(axis_angle)
    across = dx * math.sin(axis_angle) + dy * math.cos(axis_angle)
    return (length / 2 + 0.5 - along.abs()).clamp(0, 1) * (width / 2 + 0.5 - across.abs()).clamp(
        0, 1
    )


def _horizontal_grasp_detector():
    """A hand-set conv that answers a vertical bar: what a horizontal grasp (fingers closing
    along x) closes on. +1 on a 3x13 vertical strip, -1 on the flanks."""
    k = torch.zeros(1, 1, 15, 15)
    k[0, 0, 1:14, 6:9] = 1.0
    k[0, 0, 1:14, 2:5] = -1.0
    k[0, 0, 1:14, 10:13] = -1.0
    conv = nn.Conv2d(1, 1, 15, padding=7, bias=False)
    conv.weight.data.copy_(k)
    return conv


def _detect(feature, num_rotations, out_size=None):
    size = tuple(feature.shape[-2:])
    with torch.no_grad():
        scores = _horizontal_grasp_detector()(rotate_maps(feature, num_rotations))
        return unrotate_maps(scores, num_rotations, size, out_size)[0, :, 0]  # (R, H, W)


@pytest.mark.parametrize("num_rotations", [6, 8])
def test_rotation_index_is_the_closing_axis_counter_clockwise_on_screen(num_rotations):
    size, centre = (40, 48), (17, 29)  # off-centre, non-square: un-rotation must put it back
    for k in range(num_rotations):
        theta = k * math.pi / num_rotations  # closing axis of the grasp the bar affords
        bar = _bar(size, centre, theta + math.pi / 2)  # the bar lies across the closing axis
        maps = _detect(bar[None, None], num_rotations)
        assert maps[:, centre[0], centre[1]].argmax().item() == k, (
            k,
            maps[:, centre[0], centre[1]],
        )
        peak = divmod(maps[k].argmax().item(), size[1])
        assert abs(peak[0] - centre[0]) <= 1 and abs(peak[1] - centre[1]) <= 1, (k, peak)


def test_rotation_convention_on_a_hand_drawn_diagonal():
    """A bar from bottom-left to top-right (col up, row down the page as it goes left) lies at
    45° counter-clockwise on screen; a gripper closes across it at 135°: index 3 of 4."""
    feature = torch.zeros(1, 1, 33, 33)
    for t in range(-6, 7):
        for off in (-1, 0, 1):  # three pixels thick along the columns
            feature[0, 0, 16 - t, 16 + t + off] = 1.0
    maps = _detect(feature, 4)
    assert maps[:, 16, 16].argmax().item() == 3
    assert maps[3, 16, 16] > maps[1, 16, 16] + 5  # and clearly not the mirror image (45°)


def test_rotation_round_trip_and_canvas():
    assert canvas_size((16, 16)) == 24 and canvas_size((40, 48)) == 64  # >= diagonal, parity of w
    rows, cols = torch.meshgrid(torch.arange(20.0), torch.arange(20.0), indexing="ij")
    blobs = [
        torch.exp(-((rows - r) ** 2 + (cols - c) ** 2) / (2 * 3.0**2))
        for r, c in ((6, 13), (12, 5), (9, 9))
    ]
    x = torch.stack(blobs).reshape(1, 3, 20, 20).repeat(2, 1, 1, 1)  # smooth, off-centre
    y = rotate_maps(x, 6)
    assert y.shape == (12, 3, 30, 30)
    back = unrotate_maps(y, 6, (20, 20))
    assert back.shape == (2, 6, 3, 20, 20)
    assert torch.allclose(back[:, 0], x, atol=1e-5)  # θ = 0 is exact
    assert (back - x[:, None]).abs().max() < 0.05  # other angles: two bilinear resamplings
    # nothing is cut: a map's total mass survives every rotation
    ones = torch.ones(1, 1, 20, 20)
    assert torch.allclose(rotate_maps(ones, 6).sum((1, 2, 3)), torch.full((6,), 400.0), rtol=0.02)


def test_the_model_scores_through_the_same_convention():
    """The model's own rotate -> head -> un-rotate path, its head replaced by the detector,
    finds the bar's grasp at the input size (4x the working size)."""
    model = _model(num_rotations=6)
    model.head = _horizontal_grasp_detector()
    size, centre = (24, 24), (9, 14)
    for k in range(6):
        bar = _bar(size, centre, k * math.pi / 6 + math.pi / 2)[None, None]
        with torch.no_grad():
            logits = model.score_rotations(bar, size, (96, 96))
        assert logits.shape == (1, 6, 96, 96)
        choice = select_grasp(logits)
        assert choice.rotation.item() == k
        # working pixel i covers input pixels 4i .. 4i+3
        assert abs(choice.row.item() - (4 * centre[0] + 1.5)) <= 4, (k, choice)
        assert abs(choice.col.item() - (4 * centre[1] + 1.5)) <= 4, (k, choice)


# -- loss, training signal, selection, bad inputs ----------------------------------------------


def _batch():
    return {
        "pixel": torch.tensor([[3, 60], [40, 7]]),
        "rotation": torch.tensor([5, 0]),
        "label": torch.tensor([1.0, 0.0]),
    }


@pytest.mark.parametrize("radius", [0, 2])
def test_loss_touches_only_the_executed_grasp(radius):
    model = _model(label_radius=radius)
    logits = torch.randn(2, 6, SIZE, SIZE, requires_grad=True)
    loss = model.loss(AffordanceOutput(logits, torch.zeros(2, 64, 4, 4)), _batch())
    loss.backward()
    touched = logits.grad != 0
    expected = torch.zeros_like(touched)
    for b, ((row, col), r) in enumerate(
        zip(_batch()["pixel"].tolist(), _batch()["rotation"].tolist())
    ):
        for dr in range(-radius, radius + 1):
            for dc in range(-radius, radius + 1):
                if (
                    dr * dr + dc * dc <= radius * radius
                    and 0 <= row + dr < SIZE
                    and 0 <= col + dc < SIZE
                ):
                    expected[b, r, row + dr, col + dc] = True
    assert torch.equal(touched, expected)
    if radius == 0:
        want = torch.nn.functional.binary_cross_entropy_with_logits(
            torch.stack([logits[0, 5, 3, 60], logits[1, 0, 40, 7]]), torch.tensor([1.0, 0.0])
        )
        assert torch.allclose(loss, want)
    # descent raises the positive sample's logit and lowers the negative's
    assert logits.grad[0, 5, 3, 60] < 0 < logits.grad[1, 0, 40, 7]


def test_a_few_steps_on_a_fixed_batch_reduce_the_loss():
    model = _model(decoder_dropout=0.0, adapter_dropout=0.0).train()
    image, tokens, d = _inputs(4, seed=3)
    batch = {
        "pixel": torch.tensor([[10, 10], [30, 50], [50, 20], [20, 40]]),
        "rotation": torch.tensor([0, 2, 4, 1]),
        "label": torch.tensor([1.0, 0.0, 1.0, 0.0]),
    }
    trainable = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(trainable, lr=1e-3)
    losses = []
    for step in range(6):
        loss = model.loss(model(image, tokens, d), batch)
        opt.zero_grad()
        loss.backward()
        if step == 0:  # the signal reaches the adapter, the depth branch, the decoder and the head
            for name in (
                "backbone.adapter",
                "depth_encoder",
                "decoder",
                "fs_proj",
                "reduce",
                "head",
            ):
                grads = [
                    p.grad
                    for n, p in model.named_parameters()
                    if n.startswith(name) and p.grad is not None
                ]
                assert grads and any(g.abs().sum() > 0 for g in grads), name
            assert all(p.grad is None for p in model.backbone.clip.parameters())
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0], losses


def test_select_grasp_takes_the_argmax_within_the_valid_mask():
    logits = torch.randn(2, 6, 32, 40)
    logits[0, 4, 7, 30] = 10.0
    logits[1, 1, 20, 3] = 9.0
    logits[1, 2, 25, 35] = 8.0
    choice = select_grasp(AffordanceOutput(logits, torch.zeros(1)))
    assert (
        choice.row.tolist() == [7, 20]
        and choice.col.tolist() == [30, 3]
        and choice.rotation.tolist() == [4, 1]
    )
    assert torch.allclose(choice.score, torch.sigmoid(torch.tensor([10.0, 9.0])))
    valid = torch.ones(2, 32, 40, dtype=torch.bool)
    valid[1, :, :10] = False  # sample 1 may not grasp left of column 10
    row, col, rot, score = select_grasp(logits, valid)
    assert (row.tolist(), col.tolist(), rot.tolist()) == ([7, 25], [30, 35], [4, 2])
    shared = torch.zeros(32, 40, dtype=torch.bool)
    shared[25, 35] = True
    assert select_grasp(logits, shared).col.tolist() == [35, 35]
    with pytest.raises(ValueError, match="no True pixel for sample"):
        select_grasp(logits, torch.zeros(2, 32, 40, dtype=torch.bool))
    with pytest.raises(ValueError, match="valid must be a bool"):
        select_grasp(logits, torch.ones(2, 32, 40))


def test_bad_inputs_are_named():
    model = _model()
    image, tokens, d = _inputs()
    with pytest.raises(ValueError, match="pass a .* depth map"):
        model(image, tokens)
    with pytest.raises(ValueError, match="depth must be"):
        model(image, tokens, d[:, :, :32])
    out = AffordanceOutput(torch.zeros(2, 6, SIZE, SIZE), torch.zeros(1))
    bad = [
        ("pixel", torch.tensor([[3, 64], [0, 0]]), "outside the 64x64"),
        ("pixel", torch.tensor([[-1, 0], [0, 0]]), "outside"),
        ("pixel", torch.tensor([[3.0, 4.0], [0, 0]]), "integer indices"),
        ("pixel", torch.tensor([3, 4]), r"shape \(2, 2\)"),
        ("rotation", torch.tensor([6, 0]), r"batch\['rotation'\] must be in \[0, 6\)"),
        ("label", torch.tensor([2.0, 0.0]), r"batch\['label'\] must be in \[0, 1\]"),
    ]
    for key, value, message in bad:
        with pytest.raises(ValueError, match=message):
            model.loss(out, {**_batch(), key: value})
    with pytest.raises(ValueError, match=r"batch\['label'\]"):
        model.loss(out, {k: v for k, v in _batch().items() if k != "label"})
    with pytest.raises(ValueError, match="head_groups"):
        _model(head_groups=5)
