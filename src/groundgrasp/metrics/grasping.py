"""Jacquard index J@1 / J@Any for referring grasp synthesis, as a torchmetrics metric.

A sample is right at N when any of its first N decoded grasps is within the angle threshold of
some ground-truth rectangle (modulo 180°) with rectangle IoU above the IoU threshold
(groundgrasp.grasp.jacquard_hit). A sample with no decoded grasp scores 0, as in the release.
Only counts are kept as state, so DDP's sum reduction gives the single-process numbers.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torchmetrics import Metric

from ..grasp import GraspRectangle, jacquard_hit


def _as_array(grasps) -> np.ndarray:
    if isinstance(grasps, torch.Tensor):
        grasps = grasps.detach().cpu().numpy()
    if len(grasps) and isinstance(grasps[0], GraspRectangle):
        grasps = [g.as_array() for g in grasps]
    return np.asarray(grasps, dtype=np.float64).reshape(-1, 5)


class JacquardIndex(Metric):
    """`J@1` (the best grasp) and `J@Any` (any of the best `any_of`, 5 by default).

    rules: "correct" (default: true angle difference, exact rectangle IoU, annotated ground truth)
    or "release" (the release's geometry, to reproduce its numbers: see jacquard_hit).
    """

    full_state_update = False
    higher_is_better = True

    def __init__(self, any_of: int = 5, rules: str = "correct", angle_threshold: float = 30.0,
                 iou_threshold: float = 0.25, **kwargs):
        super().__init__(**kwargs)
        if rules not in ("correct", "release"):
            raise ValueError(f"metrics.jacquard.rules must be 'correct' or 'release', got {rules!r}")
        if any_of < 1:
            raise ValueError(f"metrics.jacquard.any_of must be >= 1, got {any_of}")
        self.any_of, self.rules = int(any_of), rules
        self.angle_threshold, self.iou_threshold = float(angle_threshold), float(iou_threshold)
        self.add_state("hits_at_1", torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("hits_at_any", torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("count", torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")

    def update(self, predictions: Sequence, targets: Sequence) -> None:
        """`predictions`: per sample, its decoded grasps best first ((K, 5) arrays of
        (x, y, angle, width, height) or GraspRectangle lists); `targets`: per sample, its (M, 5)
        ground-truth rectangles, in the same (original image) pixels."""
        if len(predictions) != len(targets):
            raise ValueError(f"{len(predictions)} predictions for {len(targets)} targets")
        kw = dict(rules=self.rules, angle_threshold=self.angle_threshold, iou_threshold=self.iou_threshold)
        for pred, gt in zip(predictions, targets):
            pred, gt = _as_array(pred), _as_array(gt)
            self.hits_at_1 += int(jacquard_hit(pred[:1], gt, **kw))
            self.hits_at_any += int(jacquard_hit(pred[: self.any_of], gt, **kw))
            self.count += 1

    def compute(self) -> dict[str, torch.Tensor]:
        n = self.count.clamp(min=1).double()
        return {"J@1": (self.hits_at_1.double() / n).float(), "J@Any": (self.hits_at_any.double() / n).float()}
