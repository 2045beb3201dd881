"""Learning-rate schedules of the paper's recipes, plus the short-run one of the quickstart."""

from __future__ import annotations

import math
import time
from typing import Any

import torch


def build_scheduler(opt: torch.optim.Optimizer, cfg: dict[str, Any], total_steps: int):
    """Return a Lightning lr_scheduler dict, or None for a constant rate.

    - multistep: x gamma at each epoch in `milestones` (ETOG: x0.1 at epoch 30)
    - poly: (1 - step/total) ** power, stepped per batch (ETRG: power 0.9)
    - cosine: linear warm-up for `warmup_steps`, then cosine to zero, per batch; with
      `time_budget_s` the cosine runs over wall-clock time instead of steps (for runs bounded by
      `trainer.max_time`; not bit-reproducible, since progress depends on the machine's speed)
    """
    cfg = dict(cfg)
    name = cfg.pop("name", "constant")
    if name == "constant":
        return None
    if name == "multistep":
        sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=list(cfg.get("milestones", [30])), gamma=cfg.get("gamma", 0.1))
        return {"scheduler": sched, "interval": "epoch"}
    if name == "poly":
        power = cfg.get("power", 0.9)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: max(0.0, 1 - s / total_steps) ** power)
        return {"scheduler": sched, "interval": "step"}
    if name == "cosine":
        warm = int(cfg.get("warmup_steps", 0))
        budget = cfg.get("time_budget_s")
        start: list[float] = []

        def progress(s: int) -> float:
            if budget:
                if not start:
                    start.append(time.monotonic())
                return min(1.0, (time.monotonic() - start[0]) / float(budget))
            return min(1.0, (s - warm) / max(1, total_steps - warm))

        def factor(s: int) -> float:
            if s < warm:
                return (s + 1) / warm
            return 0.5 * (1 + math.cos(math.pi * progress(s)))

        return {"scheduler": torch.optim.lr_scheduler.LambdaLR(opt, factor), "interval": "step"}
    raise ValueError(f"task.scheduler.name must be constant, multistep, poly or cosine, got {name!r}")
