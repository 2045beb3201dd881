"""The run's checkpoints: the best one by the task's monitor (ties broken by a second metric), and
`last.ckpt` after every epoch."""

from __future__ import annotations

from typing import Any

from lightning.pytorch.callbacks import Callback, ModelCheckpoint


class ValidateLastStep(Callback):
    """Validate after the last step of a run bounded by `trainer.max_steps` that ends mid-epoch.

    Lightning validates at epoch ends only, so a run whose `max_steps` is not a multiple of its
    epoch length never validated its final weights, and the best checkpoint (what the run tests)
    could not be them: the ETOG quickstart (1,000 steps, epochs of 372) tested step 744 and left
    the cosine schedule's last 256 steps unused (val mIoU 47.5 at step 744, 48.5 at step 1,000).
    Asking the loop to stop at that step makes it validate first (as early stopping does), and the
    checkpoint callback then sees the final weights' metrics.
    """

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.max_steps and trainer.max_steps > 0 and trainer.global_step >= trainer.max_steps:
            trainer.should_stop = True


class BestAndLastCheckpoint(ModelCheckpoint):
    """ModelCheckpoint whose `last.ckpt` is the latest epoch's, whatever the monitor says, and whose
    ties on the monitor are broken by a second metric (`tie_break`, better by `tie_break_mode`).

    Lightning 2.6 writes `last.ckpt` only at a step where it also saved a top-k checkpoint, so with
    `save_top_k=1` "last" was a copy of the best: a 16-epoch run whose validation loss was lowest
    at epoch 8 left no file with its final weights, and `ckpt_path=last` resumed from epoch 8 (the
    same final numbers, since data order and random states come from the checkpoint, but half the
    run repeated). This saves `last.ckpt` after each validation (or training epoch, when that is
    when checkpoints are saved) that did not already write it.

    Ties: Lightning keeps the first of epochs with equal scores. A count over a small validation set
    ties often (ETRG-A's val J@1 moves in steps of 1/261 on the synthetic OCID-VLG: two of three
    quickstart runs tied at their best, and the first of the tie had the worse mask, val mIoU 24.5
    against 34.4). With `tie_break="val/mIoU"` an epoch that equals the best score replaces it when
    its mask is better; it never outranks a higher score. Each kept checkpoint's tie-break value is
    part of the callback's state, so a resumed run decides as the uninterrupted one would.
    """

    def __init__(self, *args: Any, tie_break: str | None = None, tie_break_mode: str = "max", **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if tie_break_mode not in ("max", "min"):
            raise ValueError(f"tie_break_mode={tie_break_mode!r}: expected 'max' or 'min'")
        if tie_break is not None and self.monitor is None:
            raise ValueError(f"tie_break={tie_break!r} needs a monitor: it breaks the monitor's ties")
        self.tie_break, self.tie_break_mode = tie_break, tie_break_mode
        self.tie_values: dict[str, float] = {}  # kept checkpoint path -> its tie-break metric

    def _tie_better(self, new: float | None, old: float | None) -> bool:
        if new is None or old is None:  # a checkpoint kept before tie values were recorded: Lightning's rule
            return False
        return new > old if self.tie_break_mode == "max" else new < old

    def _tie_value(self, metrics: dict) -> float | None:
        value = metrics.get(self.tie_break) if self.tie_break else None
        return None if value is None else float(value)

    def check_monitor_top_k(self, trainer, current=None) -> bool:
        if super().check_monitor_top_k(trainer, current):
            return True
        if self.tie_break is None or current is None or not self.best_k_models:
            return False
        kth = self.kth_best_model_path
        tied = float(current) == float(self.best_k_models[kth])
        better = tied and self._tie_better(self._tie_value(trainer.callback_metrics), self.tie_values.get(kth))
        return trainer.strategy.reduce_boolean_decision(better)

    def _save_checkpoint(self, trainer, filepath: str) -> None:
        # A top-k save (its path already in best_k_models; last.ckpt never is): record the epoch's tie
        # value and re-pick the best among equal scores before writing, so the file holds them.
        if self.tie_break is not None and filepath in self.best_k_models:
            self.tie_values = {p: v for p, v in self.tie_values.items() if p in self.best_k_models and p != filepath}
            value = self._tie_value(trainer.callback_metrics)
            if value is not None:
                self.tie_values[filepath] = value
            self._pick_best_among_ties()
        super()._save_checkpoint(trainer, filepath)

    def _pick_best_among_ties(self) -> None:
        top = float(self.best_model_score)
        for path, score in self.best_k_models.items():  # in the order kept: the first wins a full tie
            if float(score) == top and self._tie_better(self.tie_values.get(path), self.tie_values.get(self.best_model_path)):
                self.best_model_path = path

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "tie_break": self.tie_break, "tie_values": dict(self.tie_values)}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        super().load_state_dict(state_dict)
        if state_dict.get("dirpath", self.dirpath) == self.dirpath and state_dict.get("tie_break") == self.tie_break:
            self.tie_values = dict(state_dict.get("tie_values", {}))

    def on_validation_end(self, trainer, pl_module) -> None:
        super().on_validation_end(trainer, pl_module)
        if not self._should_save_on_train_epoch_end(trainer):
            self._save_last_if_missed(trainer)

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        super().on_train_epoch_end(trainer, pl_module)
        if self._should_save_on_train_epoch_end(trainer):
            self._save_last_if_missed(trainer)

    def _save_last_if_missed(self, trainer) -> None:
        if self.save_last and not self._should_skip_saving_checkpoint(trainer):  # (skips a step already saved)
            self._save_last_checkpoint(trainer, self._monitor_candidates(trainer))
