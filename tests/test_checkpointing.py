"""last.ckpt is the latest epoch's even when the monitored metric stopped improving; ties on the monitor
go to the better tie-break metric, in a resumed run too."""

import lightning as L
import pytest
import torch

from groundgrasp.training.checkpointing import BestAndLastCheckpoint


class _Worsening(L.LightningModule):
    """A model whose validation loss is its epoch number: only epoch 0 is the best."""

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))

    def training_step(self, batch, batch_idx):
        return (self.w - 1).pow(2).sum()

    def validation_step(self, batch, batch_idx):
        self.log("val/loss", float(self.current_epoch))

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


def _loader():
    return torch.utils.data.DataLoader(torch.zeros(2, 1), batch_size=1)


def test_last_ckpt_is_the_final_epoch_and_best_the_monitored_one(tmp_path):
    ckpt = BestAndLastCheckpoint(dirpath=tmp_path, filename="best-epoch{epoch:03d}", auto_insert_metric_name=False,
                                 monitor="val/loss", mode="min", save_last=True, save_top_k=1)
    trainer = L.Trainer(max_epochs=3, callbacks=[ckpt], logger=False, enable_progress_bar=False,
                        enable_model_summary=False, num_sanity_val_steps=0)
    trainer.fit(_Worsening(), _loader(), _loader())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["best-epoch000.ckpt", "last.ckpt"]
    last = torch.load(tmp_path / "last.ckpt", weights_only=False)
    best = torch.load(tmp_path / "best-epoch000.ckpt", weights_only=False)
    assert (last["epoch"], last["global_step"]) == (2, 6)  # Lightning's own ModelCheckpoint: (0, 2), the best
    assert (best["epoch"], best["global_step"]) == (0, 2)
    assert not torch.equal(last["state_dict"]["w"], best["state_dict"]["w"])


SCORES = [0.1, 0.3, 0.3, 0.2, 0.3]  # val/J@1 per epoch: epochs 1, 2 and 4 tie at the best
MASKS = [0.0, 0.5, 0.7, 0.9, 0.6]   # val/mIoU per epoch: epoch 2 has the best mask of the tie


class _Tying(_Worsening):
    def validation_step(self, batch, batch_idx):
        self.log("val/J@1", SCORES[self.current_epoch])
        self.log("val/mIoU", MASKS[self.current_epoch])


def _fit(tmp_path, epochs, resume=None, **kwargs):
    ckpt = BestAndLastCheckpoint(dirpath=tmp_path, filename="best-epoch{epoch:03d}", auto_insert_metric_name=False,
                                 monitor="val/J@1", mode="max", save_last=True, **kwargs)
    trainer = L.Trainer(max_epochs=epochs, callbacks=[ckpt], logger=False, enable_progress_bar=False,
                        enable_model_summary=False, num_sanity_val_steps=0)
    trainer.fit(_Tying(), _loader(), _loader(), ckpt_path=resume)
    return ckpt


def _epoch(path):
    return torch.load(path, weights_only=False)["epoch"]


def test_ties_on_the_monitor_go_to_the_better_tie_break_metric(tmp_path):
    plain = _fit(tmp_path / "plain", 5, save_top_k=1)
    assert _epoch(plain.best_model_path) == 1  # Lightning's rule: the first of tied epochs
    broken = _fit(tmp_path / "broken", 5, save_top_k=1, tie_break="val/mIoU")
    assert _epoch(broken.best_model_path) == 2  # tied with epoch 1, a better mask; epoch 4's worse mask loses
    assert sorted(p.name for p in (tmp_path / "broken").iterdir()) == ["best-epoch002.ckpt", "last.ckpt"]
    assert broken.tie_values == {broken.best_model_path: pytest.approx(0.7)}
    (state,) = torch.load(broken.best_model_path, weights_only=False)["callbacks"].values()
    assert state["tie_values"] == {broken.best_model_path: pytest.approx(0.7)}  # the file holds its own tie value
    every = _fit(tmp_path / "every", 5, save_top_k=-1, tie_break="val/mIoU")  # every epoch kept, the same one best
    assert _epoch(every.best_model_path) == 2 and len(every.best_k_models) == 5
    lower = _fit(tmp_path / "lower", 5, save_top_k=1, tie_break="val/mIoU", tie_break_mode="min")
    assert _epoch(lower.best_model_path) == 1  # the tie-break's own direction: the lowest of 0.5, 0.7, 0.6


def test_a_resumed_run_breaks_ties_as_the_uninterrupted_one(tmp_path):
    first = _fit(tmp_path, 2, save_top_k=1, tie_break="val/mIoU")  # stops after epoch 1, the best so far
    assert _epoch(first.best_model_path) == 1
    resumed = _fit(tmp_path, 5, resume=str(tmp_path / "last.ckpt"), save_top_k=1, tie_break="val/mIoU")
    assert _epoch(resumed.best_model_path) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["best-epoch002.ckpt", "last.ckpt"]


def test_a_tie_break_needs_a_monitor_and_a_direction(tmp_path):
    with pytest.raises(ValueError, match="needs a monitor"):
        BestAndLastCheckpoint(dirpath=tmp_path, tie_break="val/mIoU")
    with pytest.raises(ValueError, match="tie_break_mode='up'"):
        BestAndLastCheckpoint(dirpath=tmp_path, monitor="val/J@1", tie_break="val/mIoU", tie_break_mode="up")
