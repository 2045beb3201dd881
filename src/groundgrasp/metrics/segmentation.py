"""mIoU, oIoU and Prec@X for referring segmentation, as one torchmetrics metric.

Arithmetic follows the release (checked by running it): foreground is `prob > threshold`
(strict), per-sample IoU = I / (U + 1e-6) in float64 (an empty ground truth scores 0), mIoU is
their mean, oIoU = sum(I) / sum(U), Prec@X = share of samples with IoU > X (strict; exact
decimal X, where the release uses float32 values). Only sums are kept as state, so DDP's sum
reduction gives exactly the single-process numbers.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torchmetrics import Metric


class ReferringSegmentationMetrics(Metric):
    full_state_update = False
    higher_is_better = True

    def __init__(self, threshold: float = 0.35, precision_at: Sequence[float] = (0.5, 0.7, 0.9), **kwargs):
        super().__init__(**kwargs)
        if not 0.0 <= threshold < 1.0:
            raise ValueError(f"metrics.threshold must be in [0, 1), got {threshold}")
        self.threshold = float(threshold)
        self.precision_at = tuple(float(x) for x in precision_at)
        self.add_state("iou_sum", torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("intersection", torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("union", torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("hits", torch.zeros(len(self.precision_at), dtype=torch.long), dist_reduce_fx="sum")

    def per_sample_iou(self, probs: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        pred = probs > self.threshold
        gt = target > 0.5 if target.is_floating_point() else target.bool()
        inter = (pred & gt).flatten(1).sum(1)
        union = (pred | gt).flatten(1).sum(1)
        return inter.double() / (union.double() + 1e-6), inter, union

    def update(self, probs: torch.Tensor | Sequence[torch.Tensor], target: torch.Tensor | Sequence[torch.Tensor]) -> None:
        """`probs`: foreground probabilities; `target`: ground-truth masks, either batched
        (B, H, W) tensors or lists of (H_i, W_i) tensors at each sample's original size."""
        if isinstance(probs, torch.Tensor):
            probs, target = [probs], [target]
        else:
            probs = [p[None] for p in probs]
            target = [t[None] for t in target]
        for p, t in zip(probs, target):
            if p.shape != t.shape:
                raise ValueError(f"prediction shape {tuple(p.shape)} != ground truth {tuple(t.shape)}")
            iou, inter, union = self.per_sample_iou(p, t.to(p.device))
            self.iou_sum += iou.sum()
            self.count += iou.numel()
            self.intersection += inter.sum()
            self.union += union.sum()
            thresholds = torch.tensor(self.precision_at, dtype=torch.float64, device=iou.device)
            self.hits += (iou[:, None] > thresholds[None]).sum(0)

    def compute(self) -> dict[str, torch.Tensor]:
        n = self.count.clamp(min=1).double()
        out = {"mIoU": self.iou_sum / n, "oIoU": self.intersection.double() / self.union.clamp(min=1).double()}
        for x, h in zip(self.precision_at, self.hits):
            out[f"Prec@{x:g}"] = h.double() / n
        return {k: v.float() for k, v in out.items()}
