"""ETOG learns: an overfit run on a few synthetic samples, and the random-object baseline."""

import pytest
import torch

from groundgrasp.baselines import random_object_miou
from groundgrasp.data.refer import ReferDataset, collate
from groundgrasp.metrics import ReferringSegmentationMetrics
from groundgrasp.training.module import GroundingTask


def test_overfit_a_few_synthetic_samples(synthetic_root):
    torch.manual_seed(0)
    ds = ReferDataset(synthetic_root, "synthetic_res", "unc", "val", synthetic_root / "images" / "train2014",
                      image_size=160, context_length=17, allowed_splits=("val",))
    # the four largest targets among a spread of samples: a few dozen steps can fit those
    items = sorted((ds[i] for i in range(0, len(ds), 3)), key=lambda it: -it["mask"].sum().item())[:4]
    batch = collate(items)
    backbone = {"name": "tiny", "weights": None, "image_size": 160, "context_length": 17, "adapter_dropout": 0.0}
    task = GroundingTask(model={"task": "res", "backbone": backbone, "dim": 64, "decoder_ffn_dim": 64, "decoder_dropout": 0.0})
    opt = torch.optim.AdamW([p for p in task.parameters() if p.requires_grad], lr=1e-3)

    def score():
        task.eval()
        with torch.no_grad():
            probs = torch.sigmoid(task(batch).logits)[:, 0]
        m = ReferringSegmentationMetrics()
        m.update(probs, batch["mask"][:, 0])
        return m.compute()["mIoU"].item()

    iou_before = score()
    losses = []
    task.train()
    for _ in range(50):  # mIoU about 0.72 after 40 steps here, 0.94 after 60
        loss = task.model.loss(task(batch), batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    iou_after = score()
    assert losses[-1] < 0.2 * losses[0], losses
    chance = batch["mask"].mean().item()  # IoU of predicting everything is about the foreground share
    assert iou_after > 0.5 and iou_after > 5 * max(iou_before, chance), (iou_before, iou_after, chance)


def test_random_object_baseline_is_well_below_one(synthetic_root):
    ds = ReferDataset(synthetic_root, "synthetic_res", "unc", "val", synthetic_root / "images" / "train2014", allowed_splits=("val",))
    miou = random_object_miou(ds)
    assert 0.05 < miou < 0.5


def test_mask_pos_weight_weighs_the_object_pixels_and_is_recorded_only_when_set():
    from groundgrasp.models.etog import ETOG

    backbone = {"name": "tiny", "weights": None, "image_size": 64, "context_length": 17}
    torch.manual_seed(0)
    plain = ETOG(backbone, dim=32, decoder_ffn_dim=32)
    weighted = ETOG(backbone, dim=32, decoder_ffn_dim=32, mask_pos_weight=4.0)
    assert "mask_pos_weight" not in plain.config and weighted.config["mask_pos_weight"] == 4.0
    logits = torch.randn(2, 1, 64, 64)
    mask = (torch.rand(2, 1, 64, 64) < 0.05).float()
    out = type("Out", (), {"logits": logits})()
    a, b = plain.loss_terms(out, {"mask": mask}), weighted.loss_terms(out, {"mask": mask})
    pos = torch.nn.functional.softplus(-logits)[mask.bool()].sum() / mask.numel()  # the object pixels' BCE share
    assert torch.allclose(b["bce"] - a["bce"], 3.0 * pos, atol=1e-5) and torch.equal(a["dice"], b["dice"])
    with pytest.raises(ValueError, match="task.model.mask_pos_weight must be > 0"):
        ETOG(backbone, mask_pos_weight=0)


def test_coord_features_give_the_fusion_absolute_position_and_survive_an_artifact(tmp_path):
    """coord_features=true: the fusion's merge reads each cell's x, y, so on a scene that is the
    same everywhere its output varies across the grid (without them only the borders differ);
    the option is recorded only when set and an artifact rebuilds it."""
    from groundgrasp import create_model, from_pretrained
    from groundgrasp.models.etog import ETOG

    backbone = {"name": "tiny", "weights": None, "image_size": 64, "context_length": 17}
    torch.manual_seed(0)
    plain, coords = ETOG(backbone, dim=32, decoder_ffn_dim=32).eval(), ETOG(backbone, dim=32, decoder_ffn_dim=32, coord_features=True).eval()
    assert "coord_features" not in plain.config and coords.config["coord_features"] is True
    assert coords.parameter_summary()["decoder"] - plain.parameter_summary()["decoder"] == 2 * 9 * 32  # two input channels of a 3x3 conv
    levels = [torch.ones(1, lvl.channels, 16 // 2**i * 2, 16 // 2**i * 2) for i, lvl in enumerate(plain.backbone.output_shapes().levels)]
    sentence = torch.ones(1, plain.backbone.output_shapes().sentence_dim)
    with torch.no_grad():
        inner = [m.fusion(levels, sentence)[0, :, 4:-4, 4:-4] for m in (plain, coords)]
    assert inner[0].std(dim=(1, 2)).max() < 1e-5  # translation-equivariant away from the borders
    assert inner[1].std(dim=(1, 2)).max() > 1e-3  # not with the coordinates

    model = create_model("res", "tiny", image_size=64, dim=32, decoder_ffn_dim=32, coord_features=True)
    with torch.no_grad():
        for p in model.parameters():
            if p.requires_grad:
                p.add_(0.01 * torch.randn_like(p))
    loaded = from_pretrained(model.save_pretrained(tmp_path / "coords"))
    assert loaded.fusion.coord_features and loaded.config["coord_features"] is True
    x, t = torch.randn(2, 3, 64, 64), torch.randint(1, 400, (2, 17))
    with torch.no_grad():
        assert torch.equal(model.eval()(x, t).logits, loaded.eval()(x, t).logits)
