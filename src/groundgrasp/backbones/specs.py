"""The CLIP architectures groundgrasp can adapt, kept as data (open_clip style)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import open_clip

# The small test architectures: CLIP-shaped, random weights, same code path as the real ones.
_TINY_TEXT = {"context_length": 77, "vocab_size": 49408, "width": 256, "heads": 4, "layers": 6}
_TINY_CONFIGS: dict[str, dict[str, Any]] = {
    "tiny": {
        "embed_dim": 256,
        "quick_gelu": True,
        "vision_cfg": {"image_size": 224, "layers": [1, 1, 1, 1], "width": 32, "patch_size": None},
        "text_cfg": _TINY_TEXT,
    },
    # Pretrained here (python src/pretrain.py) and shipped: the tiny image tower, a narrower
    # text tower (its 49,408-word token embedding is most of the file) and a 32-token context.
    "mini": {
        "embed_dim": 256,
        "quick_gelu": True,
        "vision_cfg": {"image_size": 224, "layers": [1, 1, 1, 1], "width": 32, "patch_size": None},
        "text_cfg": {"context_length": 32, "vocab_size": 49408, "width": 96, "heads": 2, "layers": 6},
    },
    "tiny_vit": {
        "embed_dim": 256,
        "quick_gelu": True,
        "vision_cfg": {"image_size": 224, "layers": 6, "width": 192, "patch_size": 16},
        "text_cfg": _TINY_TEXT,
    },
}


@dataclass(frozen=True)
class BackboneSpec:
    """What groundgrasp needs to know about one CLIP architecture."""

    name: str  # our name: r50, r101, vitb16, mini, tiny, tiny_vit
    open_clip_name: str | None  # open_clip model config name (None: config kept here)
    kind: str  # "resnet" or "vit"
    # 1-based indices of the text blocks (and, for ViT, visual blocks) after which the adapter fuses
    text_fusion_layers: tuple[int, ...] = (4, 8, 12)
    visual_fusion_layers: tuple[int, ...] = (4, 8, 12)
    # OpenAI weight file names as the `clip` package caches them in ~/.cache/clip
    openai_filename: str | None = None
    pretrained_tag: str | None = "openai"  # "bundled": weights shipped with groundgrasp
    trainable_position_embeddings: bool = False  # the release trains them for ViT only
    aliases: tuple[str, ...] = field(default_factory=tuple)

    def open_clip_config(self) -> dict[str, Any]:
        if self.open_clip_name is None:
            import copy

            return copy.deepcopy(_TINY_CONFIGS[self.name])
        cfg = open_clip.get_model_config(self.open_clip_name)
        if cfg is None:
            raise KeyError(f"open_clip has no model config {self.open_clip_name!r}")
        return cfg


BACKBONES: dict[str, BackboneSpec] = {
    "r50": BackboneSpec("r50", "RN50-quickgelu", "resnet", openai_filename="RN50.pt", aliases=("RN50", "rn50")),
    "r101": BackboneSpec("r101", "RN101-quickgelu", "resnet", openai_filename="RN101.pt", aliases=("RN101", "rn101")),
    "vitb16": BackboneSpec(
        "vitb16",
        "ViT-B-16-quickgelu",
        "vit",
        openai_filename="ViT-B-16.pt",
        trainable_position_embeddings=True,
        aliases=("ViT-B/16", "ViT-B-16", "vit_b16"),
    ),
    "mini": BackboneSpec("mini", None, "resnet", text_fusion_layers=(2, 4, 6), pretrained_tag="bundled"),
    "tiny": BackboneSpec("tiny", None, "resnet", text_fusion_layers=(2, 4, 6), pretrained_tag=None),
    "tiny_vit": BackboneSpec(
        "tiny_vit",
        None,
        "vit",
        text_fusion_layers=(2, 4, 6),
        visual_fusion_layers=(2, 4, 6),
        pretrained_tag=None,
        trainable_position_embeddings=True,
    ),
}


def get_backbone_spec(name: str) -> BackboneSpec:
    """Look a backbone up by our name or an alias; unknown names list the choices."""
    if name in BACKBONES:
        return BACKBONES[name]
    for spec in BACKBONES.values():
        if name in spec.aliases:
            return spec
    raise ValueError(f"unknown backbone {name!r}; choose one of {sorted(BACKBONES)}")
