"""ETRG-A: referring grasp synthesis (mask + quality / sin 2θ / cos 2θ / width maps), with depth fusion."""

from __future__ import annotations

import logging
import urllib.request
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
import torchvision
from torch import nn
from torchvision.models.resnet import BasicBlock

from ..modules.decoder import dice_loss
from .base import FrameFeatures, GroundingModel, loss_precision

log = logging.getLogger(__name__)

RESNET18_URL = "https://download.pytorch.org/models/resnet18-f37072fd.pth"  # torchvision IMAGENET1K_V1
# The projector's map order is the release's order of visual channel groups. (Its five biases
# come in another order, mask, quality, sin, cos, width: an importer of its weights must permute.)
PROJECTOR_MAPS = ("mask", "quality", "width", "sin", "cos")
GRASP_MAPS = ("quality", "sin", "cos", "width")  # the channels of GraspSynthesisOutput.grasp


def _imagenet_resnet18_state(weights: str | None) -> dict[str, torch.Tensor] | None:
    """ImageNet ResNet-18 weights: a local file, torch's hub cache, or a download; None if none."""
    if weights is None:
        return None
    if weights != "imagenet":
        path = Path(weights).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"model.depth_weights={weights!r}: no such file (a torchvision ResNet-18 state dict)")
        return torch.load(path, map_location="cpu", weights_only=True)
    cached = Path(torch.hub.get_dir()) / "checkpoints" / Path(RESNET18_URL).name
    if not cached.is_file():
        try:
            cached.parent.mkdir(parents=True, exist_ok=True)
            tmp = cached.with_suffix(".part")
            with urllib.request.urlopen(RESNET18_URL, timeout=10) as r, open(tmp, "wb") as f:
                f.write(r.read())
            tmp.replace(cached)
        except Exception as e:  # offline: the documented behaviour is random init, loudly
            warnings.warn(
                f"ImageNet ResNet-18 weights for the depth encoder are not available (looked for {cached}, "
                f"download from {RESNET18_URL} failed: {e}); the depth encoder starts from RANDOM weights. "
                "Put the file there (or set model.depth_weights to its path) to match the release.",
                stacklevel=3,
            )
            return None
    return torch.load(cached, map_location="cpu", weights_only=True)


class DepthEncoder(nn.Module):
    """The release's depth branch: a trainable ResNet-18 whose first conv is 3x3 stride 1, so that
    it ends on the adapter's grid (26x26 at 416 px), then a 1x1 conv to the adapter width.

    `width`: the channels of its first stage (64, doubling per stage: the release's ResNet-18).
    A narrower one has the same depth and grid at about (width/64)^2 of the compute; the CPU
    quickstarts use 16, because at 64 this branch costs 5x the rest of an ETRG-A training step on
    the mini CLIP (3.4 vs 0.56 s per batch of 8 at 160 px, fp32, 2 cores). ImageNet weights exist
    only for width 64."""

    def __init__(self, out_dim: int = 64, weights: str | None = "imagenet", width: int = 64):
        super().__init__()
        if not (isinstance(width, int) and width >= 8 and width % 8 == 0):
            raise ValueError(f"task.model.depth_width must be a multiple of 8 and >= 8 (64: the release), got {width!r}")
        if width != 64 and weights is not None:
            raise ValueError(f"task.model.depth_width={width}: ImageNet ResNet-18 weights fit only width 64; "
                             f"set task.model.depth_weights=null (random init) or depth_width=64")
        state = _imagenet_resnet18_state(weights)
        if width == 64:  # torchvision's ResNet-18, as the release builds it
            net = torchvision.models.resnet18(weights=None)
            if state is not None:
                net.load_state_dict(state)
            self._stem_conv(width)  # created and registered here, after the ResNet: as earlier seeds drew it
            self.bn1, self.relu, self.maxpool = net.bn1, net.relu, net.maxpool
            self.layer1, self.layer2, self.layer3, self.layer4 = net.layer1, net.layer2, net.layer3, net.layer4
        else:  # the same stages from torchvision's blocks, narrower
            self._stem_conv(width)
            self.bn1, self.relu = nn.BatchNorm2d(width), nn.ReLU(inplace=True)
            self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
            stages, inplanes = [], width
            for i, planes in enumerate((width, width * 2, width * 4, width * 8)):
                stride = 1 if i == 0 else 2
                down = None if stride == 1 else nn.Sequential(
                    nn.Conv2d(inplanes, planes, kernel_size=1, stride=stride, bias=False), nn.BatchNorm2d(planes))
                stages.append(nn.Sequential(BasicBlock(inplanes, planes, stride, down), BasicBlock(planes, planes)))
                inplanes = planes
            self.layer1, self.layer2, self.layer3, self.layer4 = stages
            for m in nn.ModuleList(stages).modules():  # torchvision's ResNet init
                if isinstance(m, nn.Conv2d):
                    nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        self.project = nn.Conv2d(width * 8, out_dim, kernel_size=1, bias=False)
        nn.init.kaiming_normal_(self.project.weight, mode="fan_in", nonlinearity="relu")
        self.pretrained = state is not None

    def _stem_conv(self, width: int) -> None:
        """The stride-1 3x3 first conv that replaces ResNet's 7x7 stride 2 (random init)."""
        self.conv1 = nn.Conv2d(3, width, kernel_size=3, stride=1, padding=1, bias=False)
        nn.init.kaiming_normal_(self.conv1.weight, mode="fan_in", nonlinearity="relu")

    def forward(self, depth: torch.Tensor) -> torch.Tensor:
        """(B, 1, H, W) normalised depth -> (B, (H/16)*(W/16), out_dim) tokens."""
        x = depth.expand(-1, 3, -1, -1) if depth.shape[1] == 1 else depth
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.project(x).flatten(2).transpose(1, 2)


@dataclass
class GraspSynthesisOutput:
    logits: torch.Tensor  # (B, 1, H, W) mask logits at the input size
    grasp: torch.Tensor  # (B, 4, H, W) quality, sin 2θ, cos 2θ, width (MAP_NAMES order), at the input size
    fc: torch.Tensor  # (B, 512, h, w) f_c, the pixel-words decoder output


class ETRGA(GroundingModel):
    task = "rgs"
    decoder_modules = ("fusion", "decoder", "projector")

    def __init__(
        self,
        backbone: dict[str, Any],
        depth: bool = True,
        depth_weights: str | None = "imagenet",
        depth_width: int = 64,
        dim: int = 512,
        decoder_layers: int = 3,
        decoder_heads: int = 8,
        decoder_ffn_dim: int = 512,
        decoder_dropout: float = 0.1,
        dice_weight: float = 0.1,
        grasp_weight: float = 1.0,
        mask_pos_weight: float = 1.0,
        grasp_pos_weight: float = 1.0,
        coord_features: bool = False,
    ):
        for name, value in (("mask_pos_weight", mask_pos_weight), ("grasp_pos_weight", grasp_pos_weight)):
            if not value > 0:
                raise ValueError(f"task.model.{name} must be > 0 (1 = the release's unweighted loss), got {value}")
        backbone = {**backbone, "use_depth": bool(depth)}
        super().__init__(backbone)
        self.config.update(depth=bool(depth), depth_weights=depth_weights, depth_width=depth_width, dice_weight=dice_weight, grasp_weight=grasp_weight,
                           mask_pos_weight=mask_pos_weight, grasp_pos_weight=grasp_pos_weight)
        self.use_depth = bool(depth)
        self.dice_weight, self.grasp_weight = dice_weight, grasp_weight
        self.mask_pos_weight, self.grasp_pos_weight = float(mask_pos_weight), float(grasp_pos_weight)
        self.depth_encoder = DepthEncoder(self.backbone.adapter.dim, depth_weights, depth_width) if depth else None
        self._build_decoder(dim, decoder_layers, decoder_heads, decoder_ffn_dim, decoder_dropout, num_maps=len(PROJECTOR_MAPS),
                            coord_features=coord_features)

    def forward(self, image: torch.Tensor, tokens: torch.Tensor, depth: torch.Tensor | None = None,
                frame: FrameFeatures | None = None) -> GraspSynthesisOutput:
        """`frame`: `encode_frame(image, depth)` from an earlier call on the same frame."""
        depth_tokens = self._depth_tokens(image, tokens, depth, frame)
        maps, fc = self._decode(self.backbone(image, tokens, depth_tokens, image_features=None if frame is None else frame.image))
        maps = F.interpolate(maps, size=image.shape[-2:], mode="bilinear")
        mask, quality, width, sin, cos = maps.split(1, dim=1)
        return GraspSynthesisOutput(mask, torch.cat([quality, sin, cos, width], dim=1), fc)

    def loss_terms(self, out: GraspSynthesisOutput, batch: dict) -> dict[str, torch.Tensor]:
        """Mask BCE and 1 - Dice, and the smooth-L1 of each grasp map (unweighted across terms).

        The referred object covers under 1% of an OCID-VLG frame, so a short run collapses to "no
        object anywhere" (BCE and the grasp maps' L1 are lowest there). `mask_pos_weight` weighs the
        BCE's object pixels, `grasp_pos_weight` the grasp maps' pixels on the graspable region
        (target quality > 0.05); both 1 = the release.
        """
        logits = loss_precision(out.logits)
        mask = batch["mask"].to(logits.dtype)
        pred = loss_precision(out.grasp)
        target = batch["grasp_maps"].to(pred.dtype)
        per_pixel = F.smooth_l1_loss(pred, target, reduction="none")
        if self.grasp_pos_weight != 1.0:
            per_pixel = per_pixel * (1.0 + (self.grasp_pos_weight - 1.0) * (target[:, :1] > 0.05).to(pred.dtype))
        per_map = per_pixel.mean(dim=(0, 2, 3))
        pos_weight = None if self.mask_pos_weight == 1.0 else logits.new_tensor(self.mask_pos_weight)
        terms = {"bce": F.binary_cross_entropy_with_logits(logits, mask, pos_weight=pos_weight), "dice": dice_loss(logits, mask)}
        return terms | dict(zip(GRASP_MAPS, per_map.unbind()))

    def loss(self, out: GraspSynthesisOutput, batch: dict) -> torch.Tensor:
        return self.weighted_loss(self.loss_terms(out, batch))

    def weighted_loss(self, t: dict[str, torch.Tensor]) -> torch.Tensor:
        """BCE + 0.1 Dice on the mask, smooth-L1 (weight 1) on each grasp map, as the release
        (`dice_weight`, `grasp_weight` change the two weights)."""
        loss = t["bce"] + self.dice_weight * t["dice"]
        for k in GRASP_MAPS:  # added one by one, in the release's order
            loss = loss + self.grasp_weight * t[k]
        return loss
