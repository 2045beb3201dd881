"""The Lightning module that wraps any groundgrasp model for training and evaluation."""

from __future__ import annotations

import random
import warnings
from typing import Any

import lightning as L
import numpy as np
import torch
from torch import nn

from .. import __version__
from ..checkpoint import CHECKPOINT_BACKBONE_PREFIX, META_KEY, check_identity
from ..data.letterbox import (
    unletterbox_maps,  # noqa: F401  (re-exported: its old home)
    unletterbox_probs,
)
from ..factory import model_from_config
from ..grasp import decode_grasps, decode_grasps_letterboxed
from ..hub.artifact import decoding_record
from ..metrics import JacquardIndex, ReferringSegmentationMetrics
from ..models.base import BACKBONE_PREFIX, FrameFeatures
from .schedules import build_scheduler


def _rng_state() -> dict[str, Any]:
    """torch, numpy and Python random states as plain tensors, lists and tuples (weights_only-safe)."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    return {"torch": torch.get_rng_state(), "numpy": [kind, keys.tolist(), pos, has_gauss, gauss],
            "python": random.getstate()}


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    kind, keys, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, gauss))
    version, internal, gauss_next = state["python"]
    random.setstate((version, tuple(internal), gauss_next))


def parameter_groups(model: nn.Module, lr: float, clip_lr_scale: float = 0.1) -> list[dict[str, Any]]:
    """The trainable parameters as optimiser groups: one, or under full fine-tuning a second for
    the CLIP at `clip_lr_scale` x `lr`."""
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    groups = [{"params": [p for n, p in named if not n.startswith(BACKBONE_PREFIX)]}]
    clip = [p for n, p in named if n.startswith(BACKBONE_PREFIX)]
    if clip:
        groups.append({"params": clip, "lr": lr * clip_lr_scale})
    return groups


class GroundingTask(L.LightningModule):
    """Trains the trainable parts of a groundgrasp model; the frozen CLIP never leaves memory.

    Built from plain arguments only (`model` is the model's config dict), so that
    `GroundingTask.load_from_checkpoint(path)` rebuilds it, frozen CLIP first.
    """

    def __init__(
        self,
        model: dict[str, Any],
        optimizer: dict[str, Any] | None = None,
        scheduler: dict[str, Any] | None = None,
        metrics: dict[str, Any] | None = None,
        channels_last: bool = False,
        fast_training: bool = False,
        frame_cache_mb: float = 0,
    ):
        super().__init__()
        self.save_hyperparameters()
        self.model = model_from_config(model)
        self.channels_last = channels_last
        self.fast_training = bool(fast_training)
        if self.fast_training:  # cheaper dropout and attention kernels (modules/fast_training.py)
            from ..modules.fast_training import use_fast_training_kernels

            use_fast_training_kernels(self.model)
        if channels_last:  # faster convolutions on CPU (oneDNN) and GPU alike
            self.model.to(memory_format=torch.channels_last)
        self.frame_cache = self._build_frame_cache(frame_cache_mb)
        self.optimizer_cfg = {"lr": 5e-5, "weight_decay": 0.01, **(optimizer or {})}
        self.scheduler_cfg = scheduler or {"name": "constant"}
        metrics = metrics or {}
        self.metrics_cfg = metrics
        # how this run decodes grasps: save_pretrained straight after training records it, as export does
        self.model.recorded_decoding = decoding_record(self.model.task, metrics)
        self.decode_cfg = {"threshold": 0.4, "min_distance": 2, "grasp_height": 20.0, **(metrics.get("decode") or {})}
        self.val_metrics = self._make_metrics(metrics)
        # one metric set per test dataloader (split), made when the split is first seen
        self.test_metrics: dict[int, nn.ModuleDict] = {}
        self.test_results: dict[int, dict[str, float]] = {}

    def _build_frame_cache(self, frame_cache_mb: float):
        """The per-image cache of the frozen CLIP's sentence-independent features (training/
        frame_cache.py), or None (frame_cache_mb=0, or where cached features would go stale: it
        only saves time, so it is switched off there with a warning, e.g. for
        `experiment=quickstart variant=full`)."""
        if not frame_cache_mb:
            return None
        if frame_cache_mb < 0:
            raise ValueError(f"frame_cache_mb must be >= 0 (0: no cache), got {frame_cache_mb}")
        if self.model.task == "rga":
            why_not = "ETRG-B (task=rga) trains on frames the simulator renders anew"
        else:
            why_not = self.model.backbone.image_prefix_frozen_reason()
            if why_not:
                why_not += ", so the features change as it trains"
        if why_not:
            warnings.warn(f"frame_cache_mb={frame_cache_mb:g} is off: {why_not} (set frame_cache_mb=0 to silence this)",
                          stacklevel=2)
            return None
        from .frame_cache import ImageFeatureCache

        return ImageFeatureCache(int(frame_cache_mb * 2**20))

    def _make_metrics(self, cfg: dict[str, Any]) -> nn.ModuleDict:
        """"mask" (mIoU, oIoU, Prec@X) for every task; "grasp" (J@1, J@Any) for task rgs."""
        if self.model.task == "rga":  # replayed episodes: is the executed grasp's outcome predicted?
            from torchmetrics import MetricCollection
            from torchmetrics.classification import BinaryAccuracy

            return nn.ModuleDict({"grasp": MetricCollection({"outcome_accuracy": BinaryAccuracy()})})
        metrics = {"mask": ReferringSegmentationMetrics(
            threshold=cfg.get("threshold", 0.35), precision_at=tuple(cfg.get("precision_at", (0.5, 0.7, 0.9))))}
        if self.model.task == "rgs":
            metrics["grasp"] = JacquardIndex(**(cfg.get("jacquard") or {}))
        return nn.ModuleDict(metrics)

    def decode(self, grasp_maps: np.ndarray, top_n: int):
        """Top-N grasps of one sample's (4, H, W) quality / sin / cos / width maps."""
        return decode_grasps(*grasp_maps, top_n=top_n, **self.decode_cfg)

    def setup(self, stage: str) -> None:
        # not for task=rga: its simulator evaluation after training runs the model without autocast
        if (self.fast_training and stage == "fit" and str(self.trainer.precision).startswith("bf16")
                and self.model.task != "rga"):
            from ..modules.fast_training import freeze_in_bf16

            # for the rest of this process: testing after training runs in the same precision
            saved = freeze_in_bf16(self.model)
            if saved:
                print(f"fast_training: frozen CLIP stored in bf16 ({saved / 2**20:.0f} MiB less)", flush=True)

    # -- steps -----------------------------------------------------------------------------
    def forward(self, batch: dict[str, Any]):
        image = batch["image"]
        if self.channels_last:
            image = image.contiguous(memory_format=torch.channels_last)
        if self.frame_cache is not None and "image_path" in batch:
            features = self.frame_cache.features(batch["image_path"], image, self.model.backbone.encode_image)
            return self.model(image, batch["tokens"], batch.get("depth"), frame=FrameFeatures(features))
        return self.model(image, batch["tokens"], batch.get("depth"))

    def on_fit_end(self):
        if self.frame_cache is not None:
            print(self.frame_cache.summary(), flush=True)

    def training_step(self, batch, batch_idx):
        out = self(batch)
        terms = self.model.loss_terms(out, batch)
        loss = self.model.weighted_loss(terms)
        if len(terms) > 1:  # which term moves, and which does not (e.g. mask vs grasp maps)
            self.log_dict({f"train/loss_{k}": v.detach() for k, v in terms.items()}, batch_size=batch["image"].shape[0])
        if not torch.isfinite(loss):
            raise FloatingPointError(
                f"non-finite training loss {loss.item()} at global step {self.global_step} "
                f"(epoch {self.current_epoch}, batch {batch_idx}); stopping instead of training on"
            )
        self.log("train/loss", loss, prog_bar=True, batch_size=batch["image"].shape[0])
        return loss

    def _eval_step(self, batch, metrics: nn.ModuleDict, stage: str):
        out = self(batch)
        loss = self.model.loss(out, batch)
        if self.model.task == "rga":
            b = torch.arange(len(batch["label"]), device=out.logits.device)
            executed = out.logits.float()[b, batch["rotation"], batch["pixel"][:, 0], batch["pixel"][:, 1]]
            metrics["grasp"].update(torch.sigmoid(executed), batch["label"].round().int())
            self.log(f"{stage}/loss", loss, batch_size=len(b), sync_dist=True)
            return out
        probs = torch.sigmoid(out.logits.float())[:, 0]
        if "orig_mask" in batch:  # score on masks warped back to each image's original size
            sizes = [m.shape for m in batch["orig_mask"]]
            mask_probs = unletterbox_probs(probs, batch["inverse_affine"], sizes)
            metrics["mask"].update(mask_probs, batch["orig_mask"])
            if "grasp" in metrics:
                metrics["grasp"].update(self.predicted_grasps(batch, out, metrics["grasp"].any_of, mask_probs), batch["grasps"])
        else:
            metrics["mask"].update(probs, batch["mask"][:, 0])
        self.log(f"{stage}/loss", loss, batch_size=batch["image"].shape[0], sync_dist=True)
        return out

    def predicted_grasps(self, batch, out, top_n: int, mask_probs: list[torch.Tensor] | None = None) -> list[list]:
        """Each sample's best `top_n` grasps, decoded in its original pixels (where the rectangles
        are annotated), as GraspRectangle lists, best first.

        `task.metrics.grasps_on_predicted_mask`: the quality map is multiplied by the predicted
        mask's probability first (warped back the same way: `mask_probs`, computed here when not
        given), so a grasp ranks by its quality and by how sure the model is that it lies on the
        referred object. `grasps_within_gt_mask`: by the ground-truth mask instead, whatever the
        other says (a diagnostic: the grasp head's J@1 when grounding is given). Neither: the
        release's decoding."""
        factors = [None] * len(batch["orig_mask"])
        if self.metrics_cfg.get("grasps_within_gt_mask"):
            factors = [gt.cpu().numpy() for gt in batch["orig_mask"]]
        elif self.metrics_cfg.get("grasps_on_predicted_mask"):
            if mask_probs is None:
                mask_probs = unletterbox_probs(torch.sigmoid(out.logits.float())[:, 0], batch["inverse_affine"],
                                               [m.shape for m in batch["orig_mask"]])
            factors = [np.clip(p.cpu().numpy(), 0.0, 1.0) for p in mask_probs]  # cubic warps overshoot
        out_grasp = out.grasp.detach().float().cpu().numpy()
        inverses = batch["inverse_affine"].cpu().numpy()
        return [decode_grasps_letterboxed(g, inv, tuple(gt.shape), top_n=top_n, quality_factor=f, **self.decode_cfg)
                for g, inv, gt, f in zip(out_grasp, inverses, batch["orig_mask"], factors)]

    def validation_step(self, batch, batch_idx):
        return self._eval_step(batch, self.val_metrics, "val")

    def test_step(self, batch, batch_idx, dataloader_idx: int = 0):
        if dataloader_idx not in self.test_metrics:
            self.test_metrics[dataloader_idx] = self._make_metrics(self.metrics_cfg).to(self.device)
        return self._eval_step(batch, self.test_metrics[dataloader_idx], "test")

    def on_test_epoch_start(self):
        self.test_metrics, self.test_results = {}, {}

    def on_validation_epoch_end(self):
        self._log_metrics(self.val_metrics, "val")

    def on_test_epoch_end(self):
        for idx, metrics in sorted(self.test_metrics.items()):
            self.test_results[idx] = {k: float(v) for k, v in self._compute(metrics).items()}

    @staticmethod
    def _compute(metrics: nn.ModuleDict) -> dict[str, torch.Tensor]:
        values: dict[str, torch.Tensor] = {}
        for m in metrics.values():
            values.update(m.compute())
            m.reset()
        return values

    def _log_metrics(self, metrics: nn.ModuleDict, stage: str):
        self.log_dict({f"{stage}/{k}": v for k, v in self._compute(metrics).items()}, prog_bar=True)

    # -- optimisation ------------------------------------------------------------------------
    def configure_optimizers(self):
        cfg = dict(self.optimizer_cfg)
        params = parameter_groups(self.model, cfg["lr"], float(cfg.pop("clip_lr_scale", 0.1)))
        name = cfg.pop("name", "adamw").lower()
        if name == "adamw":
            opt = torch.optim.AdamW(params, **cfg)
        elif name == "adam":
            opt = torch.optim.Adam(params, **cfg)
        else:
            raise ValueError(f"task.optimizer.name must be adamw or adam, got {name!r}")
        sched = build_scheduler(opt, self.scheduler_cfg, self._total_steps())
        if sched is None:
            return opt
        return {"optimizer": opt, "lr_scheduler": sched}

    def _total_steps(self) -> int:
        try:
            return max(int(self.trainer.estimated_stepping_batches), 1)
        except Exception:
            return 1

    # -- frozen backbone in and out of checkpoints ----------------------------------------------
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        keep = set(self.model.backbone.persistent_backbone_buffers())
        checkpoint["state_dict"] = {
            k: v
            for k, v in checkpoint["state_dict"].items()
            if not k.startswith(CHECKPOINT_BACKBONE_PREFIX) or k.removeprefix(CHECKPOINT_BACKBONE_PREFIX) in keep
        }
        checkpoint[META_KEY] = {
            "version": __version__,
            "backbone_identity": self.model.identity.to_dict(),
            "model_config": self.model.config,
            "backbone_buffers": sorted(keep),
            # random states (dropout, sentence draws), so that a resumed run continues exactly as an
            # uninterrupted one would (data order is fixed by the samplers' seed and epoch)
            "rng": _rng_state(),
        }

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        meta = checkpoint.get(META_KEY)
        if meta is None:
            from ..checkpoint import CheckpointError

            raise CheckpointError("not a groundgrasp checkpoint (no 'groundgrasp' record)")
        check_identity(self.model.identity, meta["backbone_identity"], "checkpoint")
        if "rng" in meta:
            _set_rng_state(meta["rng"])
        # Complete the adapter-only state with this model's own frozen CLIP, so that Lightning's
        # strict load still catches any missing or unexpected trainable key.
        state = checkpoint["state_dict"]
        for k, v in self.state_dict().items():
            if k.startswith(CHECKPOINT_BACKBONE_PREFIX) and k not in state:
                state[k] = v

