"""last.ckpt is the latest epoch's even when the monitored metric stopped improving."""

import lightning as L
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
