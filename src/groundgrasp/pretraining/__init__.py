"""Pretraining a small CLIP here, on image-text pairs rendered from the project's own scenes."""

from .loop import PretrainConfig, pretrain, zero_shot_check

__all__ = ["PretrainConfig", "pretrain", "zero_shot_check"]
