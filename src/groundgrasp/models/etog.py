"""ETOG: referring expression segmentation on the adapted CLIP."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F

from ..modules.decoder import dice_loss
from .base import FrameFeatures, GroundingModel, loss_precision


@dataclass
class SegmentationOutput:
    logits: torch.Tensor  # (B, 1, H, W) mask logits at the input size
    fc: torch.Tensor  # (B, 512, h, w) f_c, the pixel-words decoder output (for attention maps)


class ETOG(GroundingModel):
    task = "res"
    decoder_modules = ("fusion", "decoder", "projector")

    def __init__(
        self,
        backbone: dict[str, Any],
        dim: int = 512,
        decoder_layers: int = 3,
        decoder_heads: int = 8,
        decoder_ffn_dim: int = 512,
        decoder_dropout: float = 0.1,
        loss: str = "bce_dice",
        mask_pos_weight: float = 1.0,
        coord_features: bool = False,
    ):
        super().__init__(backbone)
        if loss not in ("bce_dice", "bce"):
            raise ValueError(f"model.loss must be 'bce_dice' (the release) or 'bce' (the paper), got {loss!r}")
        if not mask_pos_weight > 0:
            raise ValueError(f"task.model.mask_pos_weight must be > 0 (1 = the release's unweighted BCE), got {mask_pos_weight}")
        self._build_decoder(dim, decoder_layers, decoder_heads, decoder_ffn_dim, decoder_dropout, num_maps=1,
                            coord_features=coord_features)
        self.config.update(loss=loss)
        if mask_pos_weight != 1.0:  # recorded only when set: the release's configs (and artifacts) stay as they were
            self.config.update(mask_pos_weight=float(mask_pos_weight))
        self.loss_kind = loss
        self.mask_pos_weight = float(mask_pos_weight)

    def forward(self, image: torch.Tensor, tokens: torch.Tensor, depth=None, frame: FrameFeatures | None = None) -> SegmentationOutput:
        """`frame`: `encode_frame(image)` from an earlier call on the same image (skips its
        sentence-independent part)."""
        logits, fc = self._decode(self.backbone(image, tokens, image_features=None if frame is None else frame.image))
        logits = F.interpolate(logits, size=image.shape[-2:], mode="bilinear", align_corners=True)
        return SegmentationOutput(logits, fc)

    def loss_terms(self, out: SegmentationOutput, batch: dict) -> dict[str, torch.Tensor]:
        """BCE, and with loss="bce_dice" (the release) 1 - Dice, both on the full-size logits;
        `mask_pos_weight` weighs the BCE's object pixels (1 = the release)."""
        logits = loss_precision(out.logits)
        mask = batch["mask"].to(logits.dtype)
        pos_weight = None if self.mask_pos_weight == 1.0 else logits.new_tensor(self.mask_pos_weight)
        terms = {"bce": F.binary_cross_entropy_with_logits(logits, mask, pos_weight=pos_weight)}
        if self.loss_kind == "bce_dice":
            terms["dice"] = dice_loss(logits, mask)
        return terms

    def weighted_loss(self, terms: dict[str, torch.Tensor]) -> torch.Tensor:
        return terms["bce"] + terms["dice"] if "dice" in terms else terms["bce"]

    def loss(self, out: SegmentationOutput, batch: dict) -> torch.Tensor:
        return self.weighted_loss(self.loss_terms(out, batch))
