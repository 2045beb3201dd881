"""mIoU / oIoU / Prec@X against hand-computed cases and torchmetrics' own Jaccard index."""

import pytest
import torch
from torchmetrics.classification import BinaryJaccardIndex

from groundgrasp.metrics import ReferringSegmentationMetrics


def masks():
    gt = torch.zeros(3, 4, 4)
    pred = torch.zeros(3, 4, 4)
    gt[0, :2, :2] = 1  # 4 px
    pred[0, :2, :] = 0.9  # 8 px, 4 overlap: IoU 0.5
    gt[1, :, :] = 1  # 16 px
    pred[1, :3, :] = 0.36  # 12 px above 0.35: IoU 0.75
    gt[2, 0, 0] = 1  # 1 px
    pred[2, 3, 3] = 1.0  # disjoint: IoU 0
    return pred, gt


def test_hand_computed_values():
    pred, gt = masks()
    m = ReferringSegmentationMetrics(threshold=0.35)
    m.update(pred, gt)
    r = m.compute()
    assert r["mIoU"].item() == pytest.approx((0.5 + 0.75 + 0) / 3, abs=1e-6)
    assert r["oIoU"].item() == pytest.approx((4 + 12 + 0) / (8 + 16 + 2), abs=1e-6)
    # strictly greater than X: 0.5 does not pass Prec@0.5
    assert r["Prec@0.5"].item() == pytest.approx(1 / 3)
    assert r["Prec@0.7"].item() == pytest.approx(1 / 3)
    assert r["Prec@0.9"].item() == 0


def test_threshold_is_strict_and_configurable():
    pred, gt = masks()
    m = ReferringSegmentationMetrics(threshold=0.36)  # sample 1's 0.36 is no longer foreground
    m.update(pred, gt)
    assert m.compute()["mIoU"].item() == pytest.approx(0.5 / 3, abs=1e-6)


def test_empty_ground_truth_and_prediction_scores_zero_as_the_release():
    m = ReferringSegmentationMetrics()
    m.update(torch.zeros(1, 4, 4), torch.zeros(1, 4, 4))
    assert m.compute()["mIoU"].item() == 0.0


def test_oiou_equals_torchmetrics_binary_jaccard():
    g = torch.Generator().manual_seed(0)
    probs = torch.rand(6, 32, 32, generator=g)
    gt = (torch.rand(6, 32, 32, generator=g) > 0.6).float()
    m = ReferringSegmentationMetrics(threshold=0.35)
    m.update(probs, gt)
    ref = BinaryJaccardIndex(threshold=0.35 + 1e-7)  # torchmetrics uses >=, ours is strict
    ref.update(probs, gt.long())
    assert m.compute()["oIoU"].item() == pytest.approx(ref.compute().item(), abs=1e-6)


def test_list_of_original_size_masks_and_split_accumulation_agree():
    pred, gt = masks()
    whole = ReferringSegmentationMetrics()
    whole.update(pred, gt)
    parts = ReferringSegmentationMetrics()
    parts.update([pred[0], pred[1]], [gt[0], gt[1]])
    parts.update([pred[2]], [gt[2]])
    a, b = whole.compute(), parts.compute()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_custom_precision_thresholds_and_bad_threshold():
    m = ReferringSegmentationMetrics(precision_at=(0.25, 0.6))
    pred, gt = masks()
    m.update(pred, gt)
    assert set(m.compute()) == {"mIoU", "oIoU", "Prec@0.25", "Prec@0.6"}
    with pytest.raises(ValueError, match="threshold"):
        ReferringSegmentationMetrics(threshold=1.5)
    with pytest.raises(ValueError, match="shape"):
        m.update([torch.zeros(2, 2)], [torch.zeros(3, 3)])
