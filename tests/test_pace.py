"""The pace line: seconds per step and the remaining run's time, printed once, a few steps in."""

from __future__ import annotations

from types import SimpleNamespace

import lightning as L
import pytest
import torch
from conftest import compose

from groundgrasp.training.pace import PaceReport, format_duration, rounds_left_message
from groundgrasp.training.run import _callbacks


class FakeClock:
    def __init__(self):
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def _run(cb: PaceReport, clock: FakeClock, trainer, steps: int, seconds_per_step: float) -> list[str | None]:
    seen = []
    for step in range(1, steps + 1):
        clock.now += seconds_per_step
        trainer.global_step = step
        cb.on_train_batch_end(trainer, None, None, None, step - 1)
        seen.append(cb.message)
    return seen


def test_pace_is_measured_after_the_skipped_steps_and_said_once():
    clock = FakeClock()
    cb = PaceReport(skip=5, steps=20, clock=clock)
    trainer = SimpleNamespace(global_step=0, estimated_stepping_batches=1800)
    seen = _run(cb, clock, trainer, 25, 0.5)
    assert all(m is None for m in seen[:24]), "nothing before skip + steps steps"
    assert cb.seconds_per_step == pytest.approx(0.5)
    assert cb.message.startswith("pace: 0.50 s per training step on this machine (steps 5-25)")
    assert "the remaining 1,775 of 1,800 steps" in cb.message and "about 15 min" in cb.message
    assert "plus validation and testing" in cb.message
    first = cb.message
    clock.now += 1000.0  # a slow step later on changes nothing: it is said once
    trainer.global_step = 26
    cb.on_train_batch_end(trainer, None, None, None, 25)
    assert cb.message == first


def test_pace_says_nothing_when_the_run_length_is_unknown():
    clock = FakeClock()
    cb = PaceReport(skip=0, steps=3, clock=clock)
    trainer = SimpleNamespace(global_step=0, estimated_stepping_batches=float("inf"))
    _run(cb, clock, trainer, 5, 1.0)
    assert cb.seconds_per_step == pytest.approx(1.0) and cb.message == ""


@pytest.mark.parametrize("kwargs", [{"skip": -1}, {"steps": 0}])
def test_pace_rejects_bad_settings(kwargs):
    with pytest.raises(ValueError, match="PaceReport"):
        PaceReport(**kwargs)


@pytest.mark.parametrize("seconds, text", [(44.6, "45 s"), (89, "89 s"), (90, "2 min"), (1500, "25 min"), (3600, "1 h 00 min"), (7530, "2 h 06 min")])
def test_format_duration(seconds, text):
    assert format_duration(seconds) == text


class _Tiny(L.LightningModule):
    def __init__(self):
        super().__init__()
        self.layer = torch.nn.Linear(4, 1)

    def training_step(self, batch, batch_idx):
        return self.layer(batch[0]).pow(2).mean()

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.01)


def test_pace_inside_a_lightning_fit_counts_the_runs_steps():
    data = torch.utils.data.DataLoader(torch.utils.data.TensorDataset(torch.randn(40, 4)), batch_size=4)
    cb = PaceReport(skip=2, steps=5)
    trainer = L.Trainer(max_steps=30, max_epochs=100, callbacks=[cb], logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False)
    trainer.fit(_Tiny(), data)
    assert cb.seconds_per_step is not None and cb.seconds_per_step > 0
    assert "(steps 2-7)" in cb.message and "the remaining 23 of 30 steps" in cb.message


def test_the_default_callbacks_report_the_pace(tmp_path):
    cfg = compose(["experiment=quickstart"], output_dir=tmp_path)
    assert any(isinstance(c, PaceReport) for c in _callbacks(cfg))


def test_etrgb_rounds_left_message():
    assert rounds_left_message(0, 5, 300.0) is None  # round 0 explores without the model
    assert rounds_left_message(4, 5, 300.0) is None  # nothing left
    msg = rounds_left_message(1, 5, 300.0)
    assert msg.startswith("pace: about 15 min for the 3 remaining online round(s)")
