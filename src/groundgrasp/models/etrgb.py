"""ETRG-B: referring grasp affordance (task "rga"), scored over N rotations, with depth fusion.

The paper: F_a = f_s ⊙ f_c (sentence feature times the pixel-words decoder output) is rotated to
N = 6 orientations (30° steps); a fully convolutional decoder scores horizontal grasps in each
rotated map; the maps are rotated back; the grasp is the argmax over (x, y, θ) and its height z
is the depth at (x, y). It is trained after online collection in simulation with the "motion
loss" of the authors' earlier work, which is not public, and ETRG-B has no released code.

Our reading, where the paper says nothing:

- f_s (1024-d for RN50) is brought to f_c's width by a linear layer before the product.
- A 1x1 conv (no bias) narrows F_a to the head width *before* rotation. Rotation and bilinear
  resampling are linear and act per channel, so this is exactly the head's first 1x1 layer
  applied after rotation, at a fraction of the cost.
- The H/16 map is sampled straight onto a square canvas at H/4 whose side is the content's
  diagonal (VPG's padding, so no rotation cuts content): bilinear upsampling, padding and
  rotation in one interpolation. The score maps go back the same way, cropped and sampled to
  the input size in one step.
- The head: 3x3 conv-GroupNorm-ReLU blocks, dilated (1, 2, 4) so that it sees about 15 px at
  H/4 (60 px at the input), enough to tell a bar's orientation; then a 1x1 conv to one logit.
- The loss is VPG's: BCE-with-logits at the executed (pixel, rotation) only, with the grasp's
  outcome as label; `label_radius` > 0 supervises a small disc instead (ours).

Angle convention (the simulator relies on it): rotation index r scores grasps whose closing axis
is at θ_r = r·π/R counter-clockwise on screen from the image's +x (column) axis; rows point
down, so counter-clockwise on screen turns +x towards -row. This is the sign of the grasp
rectangles in `groundgrasp.grasp`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from .base import FrameFeatures, GroundingModel
from .etrg import DepthEncoder

# -- rotation machinery ------------------------------------------------------------------------


def rotation_angles(num_rotations: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """(R,) closing-axis angles θ_r = r·π/R in radians, counter-clockwise on screen from +x."""
    return torch.arange(num_rotations, device=device, dtype=dtype) * (math.pi / num_rotations)


def canvas_size(size: tuple[int, int]) -> int:
    """Side of the square canvas that holds an (h, w) map under any rotation: its diagonal.

    Same parity as w, so that at θ = 0 content columns land on canvas columns (no half-pixel blur).
    """
    h, w = size
    side = math.ceil(math.hypot(h, w))
    return side + (side - w) % 2


def _screen_rotation(angles: torch.Tensor) -> torch.Tensor:
    """(R, 2, 2) matrices rotating (x, y-down) vectors by `angles` counter-clockwise on screen."""
    cos, sin = torch.cos(angles), torch.sin(angles)
    return torch.stack([torch.stack([cos, sin], -1), torch.stack([-sin, cos], -1)], -2)


def _sample(
    x: torch.Tensor, matrices: torch.Tensor, batch: int, out_hw: tuple[int, int]
) -> torch.Tensor:
    """grid_sample `x` (batch*R, C, h, w) with R linear maps (output -> input normalised coords).

    The grid is float32 whatever the model's dtype: bf16 coordinates are off by a pixel at H/4.
    """
    n = x.shape[0]
    theta = torch.cat([matrices, matrices.new_zeros(matrices.shape[0], 2, 1)], dim=2).repeat(
        batch, 1, 1
    )
    grid = F.affine_grid(theta, [n, x.shape[1], *out_hw], align_corners=False)
    out = F.grid_sample(x.float(), grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out.to(x.dtype)


def rotate_maps(
    x: torch.Tensor, num_rotations: int, size: tuple[int, int] | None = None
) -> torch.Tensor:
    """(B, C, h', w') -> (B*R, C, S, S): the map on a diagonal-sized canvas, rotated so that a
    grasp with closing axis θ_r (counter-clockwise on screen) becomes horizontal (along +x).

    `size` (h, w) is the working resolution of the content (default: x's own); x is resampled to
    it bilinearly in the same step. Index b*R + r holds sample b at rotation r.
    """
    b, _, hx, wx = x.shape
    h, w = size if size is not None else (hx, wx)
    side = canvas_size((h, w))
    # Content rotated clockwise by θ_r: the canvas point p shows the content at rot(θ_r) p,
    # then scaled from canvas to content normalised coordinates.
    rot = _screen_rotation(rotation_angles(num_rotations, x.device))
    scale = torch.tensor([side / w, side / h], device=x.device)
    return _sample(
        x.repeat_interleave(num_rotations, dim=0), scale[None, :, None] * rot, b, (side, side)
    )


def unrotate_maps(
    y: torch.Tensor,
    num_rotations: int,
    size: tuple[int, int],
    out_size: tuple[int, int] | None = None,
) -> torch.Tensor:
    """(B*R, C, S, S) rotated maps -> (B, R, C, H, W): rotated back, cropped to the (h, w) content
    and sampled bilinearly to `out_size` (default: `size`). Inverse of `rotate_maps`."""
    n, c, s1, s2 = y.shape
    h, w = size
    side = canvas_size((h, w))
    if n % num_rotations or (s1, s2) != (side, side):
        raise ValueError(
            f"unrotate_maps: got maps {tuple(y.shape)}, "
            f"expected (B*{num_rotations}, C, {side}, {side})"
            f" for content {h}x{w}"
        )
    out_h, out_w = out_size if out_size is not None else (h, w)
    inv = _screen_rotation(-rotation_angles(num_rotations, y.device))
    scale = torch.tensor([w / side, h / side], device=y.device)
    out = _sample(y, inv * scale[None, None, :], n // num_rotations, (out_h, out_w))
    return out.reshape(n // num_rotations, num_rotations, c, out_h, out_w)


# -- outputs and grasp selection ---------------------------------------------------------------


@dataclass
class AffordanceOutput:
    logits: (
        torch.Tensor
    )  # (B, R, H, W) grasp-success logits at the input size; map r: closing axis r·π/R
    fc: torch.Tensor  # (B, dim, h, w) f_c, the pixel-words decoder output

    @property
    def probs(self) -> torch.Tensor:
        """(B, R, H, W) grasp-success probabilities."""
        return torch.sigmoid(self.logits.float())

    @property
    def num_rotations(self) -> int:
        return self.logits.shape[1]


class GraspChoice(NamedTuple):
    row: torch.Tensor  # (B,) long, input-image row
    col: torch.Tensor  # (B,) long, input-image column
    rotation: torch.Tensor  # (B,) long; closing axis rotation·π/R counter-clockwise on screen
    score: torch.Tensor  # (B,) float, success probability of the chosen grasp


def select_grasp(
    logits: torch.Tensor | AffordanceOutput, valid: torch.Tensor | None = None
) -> GraspChoice:
    """Per sample, the argmax of the (B, R, H, W) logits over (rotation, row, col).

    `valid`: (B, H, W) or (H, W) bool, True where a grasp may be chosen (e.g. pixels above the
    table); a sample with no valid pixel is an error.
    """
    if isinstance(logits, AffordanceOutput):
        logits = logits.logits
    b, r, h, w = logits.shape
    scores = logits.detach().float()
    if valid is not None:
        shape_ok = valid.dim() == 2 or (valid.dim() == 3 and valid.shape[0] == b)
        if valid.dtype != torch.bool or valid.shape[-2:] != (h, w) or not shape_ok:
            raise ValueError(
                f"valid must be a bool (B, {h}, {w}) or ({h}, {w}) mask, "
                f"got {valid.dtype} {tuple(valid.shape)}"
            )
        valid = valid.expand(b, h, w).to(scores.device)
        empty = ~valid.flatten(1).any(1)
        if empty.any():
            raise ValueError(
                f"valid mask has no True pixel for sample(s) {empty.nonzero().flatten().tolist()}"
            )
        scores = scores.masked_fill(~valid[:, None], float("-inf"))
    flat = scores.flatten(1).argmax(1)
    rotation, rest = flat // (h * w), flat % (h * w)
    return GraspChoice(
        rest // w,
        rest % w,
        rotation,
        torch.sigmoid(scores.flatten(1).gather(1, flat[:, None])[:, 0]),
    )


# -- the model ---------------------------------------------------------------------------------


def _index(batch: dict, key: str, shape: tuple[int, ...]) -> torch.Tensor:
    t = batch.get(key)
    if not isinstance(t, torch.Tensor) or tuple(t.shape) != shape:
        got = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
        raise ValueError(f"batch[{key!r}] must be a tensor of shape {shape}, got {got}")
    return t


class ETRGB(GroundingModel):
    """ETRG-B (see the module docstring for the paper and our reading).

    forward(image (B, 3, H, W), tokens (B, L), depth (B, 1, H, W) or None) -> AffordanceOutput
    with (B, R, H, W) logits: map r scores grasps whose closing axis is r·π/R counter-clockwise on
    screen from +x, centred at each pixel.
    """

    task = "rga"
    decoder_modules = ("fusion", "decoder", "fs_proj", "reduce", "head")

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
        num_rotations: int = 6,
        head_channels: Sequence[int] = (64, 64, 64),
        head_dilations: Sequence[int] = (1, 2, 4),
        head_groups: int = 8,
        label_radius: int = 0,
        head_stride: int = 4,
        background_weight: float = 0.0,
        coord_features: bool = False,
    ):
        # plain lists (a Hydra ListConfig or a tuple may come in): the config must be JSON
        head_channels = [int(c) for c in head_channels]
        head_dilations = [int(d) for d in head_dilations]
        if num_rotations < 1:
            raise ValueError(f"model.num_rotations must be >= 1, got {num_rotations}")
        if not head_channels or len(head_channels) != len(head_dilations):
            raise ValueError(
                f"model.head_channels {head_channels} and model.head_dilations {head_dilations} "
                "must be non-empty and of equal length"
            )
        if any(c % head_groups for c in head_channels):
            raise ValueError(
                f"model.head_groups={head_groups} must divide every head channel count "
                f"{head_channels}"
            )
        if head_stride not in (2, 4, 8, 16):
            raise ValueError(f"model.head_stride must be 2, 4, 8 or 16, got {head_stride}")
        if label_radius < 0:
            raise ValueError(f"model.label_radius must be >= 0, got {label_radius}")
        backbone = {**backbone, "use_depth": bool(depth)}
        super().__init__(backbone)
        self.config.update(
            depth=bool(depth),
            depth_weights=depth_weights,
            depth_width=depth_width,
            num_rotations=num_rotations,  # (the decoder sizes are recorded by _build_decoder)
            head_channels=head_channels,
            head_dilations=head_dilations,
            head_groups=head_groups,
            label_radius=label_radius,
            head_stride=head_stride,
            background_weight=background_weight,
        )
        self.use_depth = bool(depth)
        self.num_rotations, self.label_radius = num_rotations, label_radius
        # the head's working resolution: its cost grows with (canvas side)^2 x rotations x batch
        self.head_stride = head_stride
        self.background_weight = float(background_weight)
        self.depth_encoder = (
            DepthEncoder(self.backbone.adapter.dim, depth_weights, depth_width) if depth else None
        )
        # The shared decoder without the dynamic-kernel projector: ETRG-B scores from f_c itself.
        self._build_decoder(dim, decoder_layers, decoder_heads, decoder_ffn_dim, decoder_dropout, num_maps=None,
                            coord_features=coord_features)
        shapes = self.backbone.output_shapes()
        self.fs_proj = nn.Linear(shapes.sentence_dim, dim)
        # no bias, so that it commutes with the rotation (zero padding stays zero)
        self.reduce = nn.Conv2d(dim, head_channels[0], 1, bias=False)
        layers: list[nn.Module] = []
        prev = head_channels[0]
        for c, d in zip(head_channels, head_dilations):
            layers += [
                nn.Conv2d(prev, c, 3, padding=d, dilation=d, bias=False),
                nn.GroupNorm(head_groups, c),
                nn.ReLU(inplace=True),
            ]
            prev = c
        layers.append(nn.Conv2d(prev, 1, 1))
        self.head = nn.Sequential(*layers)
        for m in [self.reduce, *self.head]:
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_in", nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def angles(self, device=None) -> torch.Tensor:
        """(R,) closing-axis angle of each rotation index, radians counter-clockwise on screen."""
        return rotation_angles(self.num_rotations, device)

    def forward(
        self, image: torch.Tensor, tokens: torch.Tensor, depth: torch.Tensor | None = None, frame: FrameFeatures | None = None
    ) -> AffordanceOutput:
        depth_tokens = self._depth_tokens(image, tokens, depth, frame)
        feats = self.backbone(image, tokens, depth_tokens, image_features=None if frame is None else frame.image)
        fc = self._fc(feats)
        fa = fc * self.fs_proj(feats.sentence)[:, :, None, None]  # F_a = f_s ⊙ f_c
        h, w = image.shape[-2:]
        return AffordanceOutput(self.score_rotations(self.reduce(fa), (h // self.head_stride, w // self.head_stride), (h, w)), fc)

    def score_rotations(
        self, x: torch.Tensor, size: tuple[int, int], out_size: tuple[int, int]
    ) -> torch.Tensor:
        """(B, C, h', w') narrowed F_a -> (B, R, H, W) logits: rotate onto the canvas at `size`,
        score horizontal grasps with the shared head (the R rotations batched), rotate back."""
        scores = self.head(rotate_maps(x, self.num_rotations, size))
        return unrotate_maps(scores, self.num_rotations, size, out_size)[:, :, 0]

    def loss(self, out: AffordanceOutput, batch: dict) -> torch.Tensor:
        """BCE-with-logits at the executed grasp only (VPG): batch["pixel"] (B, 2) long (row, col)
        in input-image coordinates, batch["rotation"] (B,) long, batch["label"] (B,) in [0, 1]
        (1: the grasp lifted the referred object). With `label_radius` > 0 every pixel within
        that many pixels of the executed one, same rotation, gets the label (ours); each sample
        then weighs the same."""
        logits = out.logits.float()
        b, r, h, w = logits.shape
        pixel, rotation = _index(batch, "pixel", (b, 2)), _index(batch, "rotation", (b,))
        label = _index(batch, "label", (b,)).to(logits.device, torch.float32)
        for key, t in (("pixel", pixel), ("rotation", rotation)):
            if t.is_floating_point() or t.is_complex() or t.dtype == torch.bool:
                raise ValueError(f"batch[{key!r}] must hold integer indices, got {t.dtype}")
        pixel, rotation = pixel.to(logits.device), rotation.to(logits.device)
        rows, cols = pixel[:, 0], pixel[:, 1]
        if ((rows < 0) | (rows >= h) | (cols < 0) | (cols >= w)).any():
            raise ValueError(
                f"batch['pixel'] has (row, col) outside the {h}x{w} input image: {pixel.tolist()}"
            )
        if ((rotation < 0) | (rotation >= r)).any():
            raise ValueError(f"batch['rotation'] must be in [0, {r}), got {rotation.tolist()}")
        if not torch.isfinite(label).all() or ((label < 0) | (label > 1)).any():
            raise ValueError(f"batch['label'] must be in [0, 1], got {label.tolist()}")
        maps = logits[torch.arange(b, device=logits.device), rotation]  # (B, H, W)
        region = batch.get("label_region")
        if self.label_radius == 0 and region is None:
            loss = F.binary_cross_entropy_with_logits(
                maps[torch.arange(b, device=maps.device), rows, cols], label
            )
        else:
            ys = torch.arange(h, device=maps.device)[None, :, None] - rows[:, None, None]
            xs = torch.arange(w, device=maps.device)[None, None, :] - cols[:, None, None]
            disc = (ys * ys + xs * xs <= self.label_radius**2).float()
            if region is not None:  # (B, H, W) bool: e.g. the lifted object (data.lifted_region)
                if tuple(region.shape) != (b, h, w):
                    raise ValueError(f"batch['label_region'] must be ({b}, {h}, {w}), got {tuple(region.shape)}")
                disc = torch.maximum(disc, region.to(disc.device, disc.dtype))
            bce = F.binary_cross_entropy_with_logits(
                maps, label[:, None, None].expand_as(maps), reduction="none"
            )
            loss = ((bce * disc).sum((1, 2)) / disc.sum((1, 2))).mean()
        if self.background_weight > 0:
            # ours: every untried (pixel, rotation) is taken as a weak failure, so that the argmax
            # goes where grasps were seen to work rather than to maps nothing has constrained
            loss = loss + self.background_weight * F.binary_cross_entropy_with_logits(
                logits, torch.zeros_like(logits)
            )
        return loss

    def select_grasp(self, out: AffordanceOutput, valid: torch.Tensor | None = None) -> GraspChoice:
        """(row, col, rotation, score) per sample: the argmax over (rotation, row, col); see
        `select_grasp`. The grasp angle is `self.angles()[rotation]`, the height the depth there."""
        return select_grasp(out, valid)
