"""Several adapters on one frozen CLIP, switched per call.

ETOG, ETRG-A and ETRG-B artifacts trained on the same CLIP weights share its ~100 M frozen
parameters: the set holds one backbone plus each artifact's trainable modules. Artifacts that
carry backbone BatchNorm statistics (the release's BatchNorm mode, converted official
checkpoints) have them swapped into the shared CLIP when they are selected.
"""

from __future__ import annotations

from pathlib import Path

import torch

from ..backbones.frozen_clip import reuse_clip
from ..models.base import GroundingModel
from .artifact import (
    ArtifactError,
    build_unloaded,
    load_tensors_into,
    read_artifact_info,
    resolve_artifact,
)


class AdapterSet:
    """`adapters = AdapterSet(weights="openai"); adapters.add("seg", "etog_r50"); adapters.add(
    "grasp", "etrg_r50"); adapters["grasp"].predict(image, "the mug", depth=depth)`."""

    def __init__(self, weights: str | None = "auto", device: str | torch.device = "cpu"):
        self.weights, self.device = weights, device
        self.models: dict[str, GroundingModel] = {}
        self._clip = None
        self._identity = None
        self._pristine: dict[str, torch.Tensor] = {}  # the CLIP's own BatchNorm statistics
        self._statistics: dict[str, dict[str, torch.Tensor]] = {}  # per adapter, when it has its own
        self.active: str | None = None

    def add(self, name: str, source: str | Path) -> GroundingModel:
        if name in self.models:
            raise ValueError(f"an adapter named {name!r} is already loaded")
        if read_artifact_info(resolve_artifact(source)).model_config.get("backbone", {}).get("finetune"):
            raise ArtifactError(f"{source} is a full fine-tuning artifact: it carries its own CLIP, which adapters in a set "
                                "cannot share; load it alone with groundgrasp.from_pretrained")
        if self._clip is None:
            model, info = build_unloaded(source, self.weights)
            self._clip, self._identity = model.backbone.clip, model.identity
            # before any artifact writes its own BatchNorm statistics into the shared CLIP
            self._pristine = {k: v.detach().clone() for k, v in self._clip.named_buffers() if _is_bn_stat(k)}
        else:
            ident = read_artifact_info(resolve_artifact(source)).identity
            if ident.arch != self._identity.arch:
                raise ArtifactError(f"{source} is for backbone {ident.arch}, the set's CLIP is {self._identity.arch}")
            with reuse_clip(self._clip, self._identity):
                model, info = build_unloaded(source, self.weights)
            if model.backbone.clip is not self._clip:
                raise ArtifactError(
                    f"{source} was trained on CLIP weights {ident.weights or 'RANDOM'} (image size {ident.image_size}); "
                    f"the set's CLIP is {self._identity.weights or 'RANDOM'} (image size {self._identity.image_size}): "
                    "they cannot share one backbone"
                )
        load_tensors_into(model, info)
        model.artifact_info, model.recorded_decoding = info, info.decoding
        model = model.to(self.device).eval()
        buffers = {b for b in info.backbone_buffers}
        if buffers:  # loading wrote them into the shared CLIP: keep this adapter's copy
            self._statistics[name] = {k: v.detach().clone() for k, v in self._clip.named_buffers() if k in buffers}
        self.models[name] = model
        self.active = name
        self._restore(name)
        return model

    def _restore(self, name: str) -> None:
        stats = self._statistics.get(name, self._pristine)
        with torch.no_grad():
            for k, v in self._clip.named_buffers():
                if k in stats:
                    v.copy_(stats[k])

    def use(self, name: str) -> GroundingModel:
        """Select an adapter (swapping BatchNorm statistics if they differ) and return its model."""
        if name not in self.models:
            raise KeyError(f"no adapter named {name!r}; loaded: {sorted(self.models)}")
        if name != self.active:
            if name in self._statistics or self.active in self._statistics:
                self._restore(name)
            self.active = name
        return self.models[name]

    __getitem__ = use

    def predict(self, name: str, image, text, depth=None, **options):
        return self.use(name).predict(image, text, depth, **options)

    def parameter_count(self) -> dict[str, int]:
        """Unique parameters held in memory: the shared CLIP once, plus each adapter's own."""
        if self._clip is None:
            return {"backbone": 0, "total": 0}
        seen = {id(p) for p in self._clip.parameters()}
        shared, out = sum(p.numel() for p in self._clip.parameters()), {}
        for name, model in self.models.items():
            own = [p for p in model.parameters() if id(p) not in seen]
            seen.update(id(p) for p in own)
            out[name] = sum(p.numel() for p in own)
        return {"backbone": shared, **out, "total": shared + sum(out.values())}


def _is_bn_stat(name: str) -> bool:
    return name.rsplit(".", 1)[-1] in ("running_mean", "running_var", "num_batches_tracked")


__all__ = ["AdapterSet"]
