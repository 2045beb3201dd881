"""What every groundgrasp model shares: a frozen adapted CLIP, trainable parts, their bookkeeping."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from ..modules.decoder import DynamicKernelProjector, PixelSentenceFusion, PixelWordsDecoder
from ..modules.vl_adapter import AdaptedBackbone

BACKBONE_PREFIX = "backbone.clip."


@dataclass
class FrameFeatures:
    """The sentence-independent part of a forward pass for one frame (`encode_frame`)."""

    image: torch.Tensor  # backbone.encode_image(image): (1, ...) up to the first fusion point
    depth_tokens: torch.Tensor | None = None  # the depth branch's tokens (models that fuse depth)


def loss_precision(t: torch.Tensor) -> torch.Tensor:
    """Losses in float32 at least: half / bfloat16 outputs of mixed precision are upcast, float64
    (the parity checks) is kept."""
    return t if t.dtype == torch.float64 else t.float()


class GroundingModel(nn.Module):
    """Base class: `self.backbone` is an AdaptedBackbone; everything else is trainable.

    Subclasses build their decoder/head from `self.backbone.output_shapes()` and record the plain
    arguments they were built with in `self.config` (so a checkpoint or an artifact rebuilds them).
    """

    task: str = "backbone"
    # top-level module names counted as "decoder" and "depth" in parameter_summary()
    decoder_modules: tuple[str, ...] = ()
    depth_modules: tuple[str, ...] = ("depth_encoder",)

    def __init__(self, backbone: dict[str, Any]):
        super().__init__()
        self.config: dict[str, Any] = {"task": self.task, "backbone": dict(backbone)}
        self.backbone = AdaptedBackbone(**backbone)

    @property
    def identity(self):
        return self.backbone.identity

    def _count(self, module: nn.Module | None, trainable: bool | None = None) -> int:
        if module is None:
            return 0
        return sum(p.numel() for p in module.parameters() if trainable is None or p.requires_grad == trainable)

    def parameter_summary(self) -> dict[str, int]:
        """Parameter counts: adapter, decoder, depth, backbone (frozen CLIP), trainable, total."""
        summary = {
            "adapter": self._count(self.backbone.adapter),
            "decoder": sum(self._count(getattr(self, n, None)) for n in self.decoder_modules),
            "depth": sum(self._count(getattr(self, n, None)) for n in self.depth_modules),
            "backbone": self._count(self.backbone.clip),
        }
        summary["trainable"] = sum(p.numel() for p in self.parameters() if p.requires_grad)
        summary["total"] = sum(p.numel() for p in self.parameters())
        return summary

    def format_parameter_summary(self) -> str:
        s = self.parameter_summary()
        pct = 100 * s["trainable"] / max(s["total"], 1)
        rows = [f"  {k:<10} {v:>13,}" for k, v in s.items()]
        bb = self.backbone
        fusion = bb.fusion + ("" if getattr(bb.adapter, "forward_layers", True) else " w/o forward layers")
        head = f"{type(self).__name__} on {self.identity.arch}, fusion {fusion} ({pct:.2f}% trainable)"
        if bb.finetune:
            head += "\n  full fine-tuning: the CLIP trains too, and checkpoints / artifacts save it"
        return head + "\n" + "\n".join(rows)

    # -- the trainable state: everything but the frozen CLIP (plus BN statistics it must carry)
    def trainable_state_dict(self) -> dict[str, torch.Tensor]:
        keep = {BACKBONE_PREFIX + n for n in self.backbone.persistent_backbone_buffers()}
        return {k: v for k, v in self.state_dict().items() if not k.startswith(BACKBONE_PREFIX) or k in keep}

    # -- the decoder the heads share: pixel-sentence fusion, pixel-words decoder, projector -------
    def _build_decoder(self, dim: int, layers: int, heads: int, ffn_dim: int, dropout: float, num_maps: int | None,
                       coord_features: bool = False) -> None:
        """Pixel-sentence fusion and pixel-words decoder (-> f_c), plus the dynamic-kernel
        projector to `num_maps` maps (None: a head of its own reads f_c, as ETRG-B's).
        `coord_features`: the fusion's merge also reads each cell's coordinates (not the release's)."""
        self.config.update(dim=dim, decoder_layers=layers, decoder_heads=heads, decoder_ffn_dim=ffn_dim,
                           decoder_dropout=dropout)
        if coord_features:  # recorded only when set: the release's configs (and artifacts) stay as they were
            self.config.update(coord_features=True)
        shapes = self.backbone.output_shapes()
        self.fusion = PixelSentenceFusion(shapes, dim, coord_features=coord_features)
        self.decoder = PixelWordsDecoder(shapes.word_dim, dim, layers, heads, ffn_dim, dropout)
        if num_maps is not None:
            self.projector = DynamicKernelProjector(shapes.sentence_dim, dim, num_maps=num_maps)

    def _fc(self, feats) -> torch.Tensor:
        """Backbone features -> f_c (B, dim, H/16, W/16), the pixel-words decoder output."""
        return self.decoder(self.fusion(feats.levels, feats.sentence), feats.words, feats.pad_mask)

    @torch.no_grad()
    def encode_frame(self, image: torch.Tensor, depth: torch.Tensor | None = None) -> FrameFeatures:
        """What does not depend on the sentence, for one frame (batch 1): the backbone's image
        path up to its first fusion and the whole depth branch. `forward(..., frame=)` reuses it,
        so each further question about the same frame skips that work."""
        depth_tokens = self._depth_tokens(image, image.new_zeros(1, 1, dtype=torch.long), depth) if getattr(self, "use_depth", False) else None
        return FrameFeatures(self.backbone.encode_image(image), depth_tokens)

    def _depth_tokens(self, image: torch.Tensor, tokens: torch.Tensor, depth: torch.Tensor | None,
                      frame: FrameFeatures | None = None) -> torch.Tensor | None:
        """Depth-branch tokens for models that fuse depth (None otherwise). One depth map may
        serve several sentences (batch 1 with N token rows): it is encoded once."""
        if not getattr(self, "use_depth", False):
            return None
        if frame is not None and frame.depth_tokens is not None:
            out = frame.depth_tokens
            return out.expand(tokens.shape[0], -1, -1) if out.shape[0] == 1 and tokens.shape[0] > 1 else out
        name = type(self).__name__
        if depth is None:
            raise ValueError(f"this {name} model fuses depth (model.depth=true): pass a (B, 1, H, W) depth map")
        if depth.dim() != 4 or depth.shape[1] != 1 or depth.shape[0] not in (1, image.shape[0]) or depth.shape[-2:] != image.shape[-2:]:
            raise ValueError(f"{name}: depth must be (B, 1, H, W) matching the image {tuple(image.shape)}, got {tuple(depth.shape)}")
        out = self.depth_encoder(depth.to(image.dtype))
        if out.shape[0] == 1 and tokens.shape[0] > 1:
            out = out.expand(tokens.shape[0], -1, -1)
        return out

    def _decode(self, feats) -> tuple[torch.Tensor, torch.Tensor]:
        """Backbone features -> ((B, num_maps, H/4, W/4) logits, f_c)."""
        fc = self._fc(feats)
        return self.projector(fc, feats.sentence), fc

    # -- sharing and using -------------------------------------------------------------------------
    def save_pretrained(self, directory, metrics: dict[str, Any] | None = None, dtype: str = "float32", **kwargs):
        """Write an artifact folder (adapter_config.json, adapter_model.safetensors, README.md)
        holding only the trainable tensors; `dtype="bfloat16"` halves it."""
        from ..hub.artifact import save_artifact

        return save_artifact(self, directory, metrics=metrics, dtype=dtype, **kwargs)

    def push_to_hub(self, repo_id: str, **kwargs) -> str:
        """Save as an artifact and upload it to the Hugging Face hub (huggingface_hub)."""
        from ..hub.artifact import push_to_hub

        return push_to_hub(self, repo_id, **kwargs)

    def predict(self, image, text, depth=None, **options):
        """A `Prediction` (or a list, for a list of sentences run as one batch) in the image's
        pixels; `options` go to `groundgrasp.inference.Predictor` (threshold, top_k, precision)."""
        from ..inference import Predictor

        return Predictor(self, **options)(image, text, depth)

    def loss_terms(self, out, batch: dict) -> dict[str, torch.Tensor]:
        """The training loss's terms, unweighted, by name (logged as train/loss_<name>);
        `weighted_loss(terms)` is `loss()`. Models with a single term return {"loss": loss}."""
        return {"loss": self.loss(out, batch)}

    def weighted_loss(self, terms: dict[str, torch.Tensor]) -> torch.Tensor:
        return terms["loss"]

    def forward(self, image, tokens, depth=None):  # the bare backbone, for task="backbone"
        return self.backbone(image, tokens)
