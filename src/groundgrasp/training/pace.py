"""How long this run will take on this machine, said early: the step counts are fixed (so a seed
gives the same numbers everywhere), which makes the wall time a property of the CPU.

The same quickstart step (ETOG, batch 8, 160 px, fp32, 2 threads) took 0.27 s on one 2-core AMD
EPYC and 0.71-1.07 s on another of the same name and flags, so "about 10 minutes" on one is half
an hour on the other. Lightning's progress bar gives the current epoch's remaining time only;
this prints the whole run's once, a few steps in.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

from lightning.pytorch.callbacks import Callback
from lightning.pytorch.utilities import rank_zero_info


def format_duration(seconds: float) -> str:
    """'45 s', '12 min', '1 h 05 min'."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    minutes = round(seconds / 60)
    if minutes < 60:
        return f"{minutes} min"
    return f"{minutes // 60} h {minutes % 60:02d} min"


class PaceReport(Callback):
    """Times training steps `skip` to `skip + steps` (the first steps pay for warm-up: allocator,
    oneDNN kernel choice) and prints the seconds per step and the time the remaining steps will
    take at that pace. Validation, testing and data generation come on top (said in the line).
    Prints nothing when the run's length is unknown (no max_steps and no max_epochs)."""

    def __init__(self, skip: int = 5, steps: int = 20, clock: Callable[[], float] = time.perf_counter):
        if skip < 0 or steps < 1:
            raise ValueError(f"PaceReport: skip must be >= 0 and steps >= 1, got skip={skip}, steps={steps}")
        self.skip, self.steps, self.clock = int(skip), int(steps), clock
        self._start: float | None = None
        self._start_step = 0
        self.seconds_per_step: float | None = None  # once measured
        self.message: str | None = None

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if self.message is not None:
            return
        done = trainer.global_step  # optimizer steps taken so far
        if self._start is None:
            if done >= self.skip:
                self._start, self._start_step = self.clock(), done
            return
        if done - self._start_step < self.steps:
            return
        self.seconds_per_step = (self.clock() - self._start) / (done - self._start_step)
        total = trainer.estimated_stepping_batches
        if total is None or not math.isfinite(total) or total <= 0:
            self.message = ""
            return
        left = max(int(total) - done, 0)
        self.message = (
            f"pace: {self.seconds_per_step:.2f} s per training step on this machine (steps "
            f"{self._start_step}-{done}), so about {format_duration(left * self.seconds_per_step)} for "
            f"the remaining {left:,} of {int(total):,} steps, plus validation and testing"
        )
        rank_zero_info(self.message)


def rounds_left_message(round_index: int, rounds: int, round_seconds: float) -> str | None:
    """ETRG-B's online rounds: the time the rounds after `round_index` will take at this round's
    pace; None after round 0 (it explores without the model: a poor guide) and after the last."""
    left = rounds - 1 - round_index
    if round_index == 0 or left <= 0:
        return None
    return (f"pace: about {format_duration(left * round_seconds)} for the {left} remaining online round(s) at this "
            "round's pace, then the replay and the simulator evaluation")
