"""The bi-directional vision-language adapter and the frozen CLIP run stage by stage around it.

Follows the official release (hjy-u/ETOG, hjy-u/ETRG-RGS): three fusion points (after text
blocks 4, 8, 12 paired with ResNet layer2/3/4 or ViT blocks 4/8/12), a 64-wide self-attention
adapter over the concatenated [depth; visual; text] tokens, write-back into the frozen towers,
and "forward layers" that add the last adapter output to the final visual map and text tokens.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ..backbones.frozen_clip import BackboneIdentity, load_clip
from ..backbones.specs import BackboneSpec, get_backbone_spec
from .attention import Attention, scaled_dot_product_attention


@dataclass
class BackboneOutput:
    """What the adapted backbone hands to a decoder."""

    levels: list[torch.Tensor]  # three visual maps (B, C_i, H_i, W_i), finest first
    words: torch.Tensor  # (B, L, D_text) word features after the final LayerNorm
    pad_mask: torch.Tensor  # (B, L) bool, True where the token is padding
    sentence: torch.Tensor  # (B, D_embed) end-of-text feature after the text projection


@dataclass(frozen=True)
class LevelShape:
    channels: int
    stride: int


@dataclass(frozen=True)
class BackboneShapes:
    """The shape contract decoders size themselves from (detectron2's `output_shape`)."""

    levels: tuple[LevelShape, ...]
    word_dim: int
    sentence_dim: int
    adapter_dim: int
    adapter_grid_stride: int  # stride of the grid every adapter stage works on (16)


class VLAdapterBlock(nn.Module):
    """Self-attention over [depth; visual; text] tokens, LayerNorm after attention, then FFN.

    As released: no padding mask inside the adapter, no norm after the FFN.
    """

    def __init__(self, dim: int = 64, heads: int = 4, ffn_dim: int = 128, dropout: float = 0.1):
        super().__init__()
        self.attn = Attention(dim, heads, dropout=dropout, batch_first=True)
        self.norm = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_dim), nn.ReLU(), nn.Dropout(dropout), nn.Linear(ffn_dim, dim))
        self.drop_attn = nn.Dropout(dropout)
        self.drop_ffn = nn.Dropout(dropout)

    def forward(self, streams: list[torch.Tensor]) -> list[torch.Tensor]:
        lengths = [s.shape[1] for s in streams]
        x = torch.cat(streams, dim=1)
        x = self.norm(x + self.drop_attn(self.attn(x, x, x, need_weights=False)[0]))
        x = x + self.drop_ffn(self.ffn(x))
        return list(torch.split(x, lengths, dim=1))


def init_like_release(module: nn.Module) -> None:
    """The release's (and ETRIS's) init: linear N(0, 0.02) with zero bias, convolutions Kaiming
    (fan-out), LayerNorm (1, 0). nn.MultiheadAttention's packed in-projection keeps its own
    (xavier) init there too, since it is not an nn.Linear."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, 0, 0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


def _scale_conv(c_in: int, c_out: int, factor_log2: int) -> nn.Module:
    """A conv that moves a map by 2**factor_log2 in stride: >0 down (strided conv), <0 up (transposed)."""
    if factor_log2 > 0:
        k = 2**factor_log2
        return nn.Conv2d(c_in, c_out, k, stride=k, bias=False)
    if factor_log2 < 0:
        k = 2 ** (-factor_log2)
        return nn.ConvTranspose2d(c_in, c_out, k, stride=k, bias=False)
    return nn.Conv2d(c_in, c_out, 1, bias=False)


class VLAdapter(nn.Module):
    """All trainable pieces that sit between the frozen towers (the paper's bridge)."""

    def __init__(
        self,
        kind: str,
        visual_dims: list[int],
        visual_strides: list[int],
        text_dim: int,
        embed_dim: int,
        final_visual_stride: int,
        dim: int = 64,
        heads: int = 4,
        ffn_dim: int = 128,
        dropout: float = 0.1,
        grid_stride: int = 16,
        use_depth: bool = False,
        forward_layers: bool = True,
    ):
        super().__init__()
        self.kind = kind
        self.dim = dim
        self.use_depth = use_depth
        self.forward_layers = forward_layers
        n = len(visual_dims)
        self.blocks = nn.ModuleList(VLAdapterBlock(dim, heads, ffn_dim, dropout) for _ in range(n))
        self.text_down = nn.ModuleList(nn.Linear(text_dim, dim) for _ in range(n))
        self.text_up = nn.ModuleList(nn.Linear(dim, text_dim) for _ in range(n))
        self.visual_norm = nn.ModuleList(nn.LayerNorm(dim) for _ in range(n))
        self.text_norm = nn.ModuleList(nn.LayerNorm(dim) for _ in range(n))
        # The release normalises depth tokens entering the first two adapters only.
        self.depth_norm = nn.ModuleList(nn.LayerNorm(dim) for _ in range(n - 1)) if use_depth else None
        if kind == "resnet":
            # log2 of how far each stage's map must shrink to reach the adapter grid (<0: grow)
            shifts = [int(math.log2(grid_stride / s)) for s in visual_strides]
            self.visual_down = nn.ModuleList(_scale_conv(c, dim, sh) for c, sh in zip(visual_dims, shifts))
            self.visual_up = nn.ModuleList(_scale_conv(dim, c, -sh) for c, sh in zip(visual_dims, shifts))
            forward_visual = _scale_conv(dim, embed_dim, int(math.log2(final_visual_stride / grid_stride)))
        else:
            self.visual_down = nn.ModuleList(nn.Linear(c, dim) for c in visual_dims)
            self.visual_up = nn.ModuleList(nn.Linear(dim, c) for c in visual_dims)
            forward_visual = nn.Linear(dim, embed_dim)
        if forward_layers:  # the paper's "FL"; without them (`forward_layers=False`) the Table II ablation
            self.forward_visual = forward_visual
            self.forward_text = nn.Linear(dim, text_dim)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        init_like_release(self)

    def final_visual(self, prev, grid) -> torch.Tensor | None:
        """The forward layers' term for the final visual map (ResNet: a map; ViT: per token)."""
        if not self.forward_layers:
            return None
        v = prev[0]
        if self.kind == "resnet":
            v = v.transpose(1, 2).reshape(v.shape[0], -1, *grid)
        return self.forward_visual(v)

    def final_text(self, prev) -> torch.Tensor | None:
        """The forward layers' term for the final text tokens."""
        return self.forward_text(prev[1]) if self.forward_layers else None

    def fuse(self, stage: int, vis: torch.Tensor, txt: torch.Tensor, depth: torch.Tensor | None, prev,
             pad_mask: torch.Tensor | None = None, language: torch.Tensor | None = None):
        """One fusion point. Returns the updated CLIP features and the adapter's own outputs.
        (`pad_mask` and `language` serve other fusion designs: the release uses neither.)"""
        if self.kind == "resnet":
            v = self.visual_down[stage](vis)
            b, c, h, w = v.shape
            v = v.flatten(2).transpose(1, 2)
        else:
            v = self.visual_down[stage](vis)
            h = w = None
        t = self.text_down[stage](txt)
        if prev is None:
            v, t = self.visual_norm[stage](v), self.text_norm[stage](t)
            d = self.depth_norm[0](depth) if depth is not None else None
        else:
            pv, pt, pd = prev
            v, t = self.visual_norm[stage](v + pv), self.text_norm[stage](t + pt)
            d = None
            if pd is not None:
                d = self.depth_norm[stage](pd) if stage < len(self.blocks) - 1 else pd
        streams = ([d] if d is not None else []) + [v, t]
        out = self.blocks[stage](streams)
        d, v, t = (out[0], out[1], out[2]) if d is not None else (None, out[0], out[1])
        if self.kind == "resnet":
            v_map = v.transpose(1, 2).reshape(b, c, h, w)
            vis = vis + self.visual_up[stage](v_map)
        else:
            vis = vis + self.visual_up[stage](v)
        txt = txt + self.text_up[stage](t)
        return vis, txt, (v, t, d), (h, w)


def causal_mask(length: int, device, dtype=torch.float32) -> torch.Tensor:
    return torch.full((length, length), float("-inf"), device=device, dtype=dtype).triu_(1)


def dense_attention_pool(pool: nn.Module, x: torch.Tensor, relu: bool = True) -> torch.Tensor:
    """CLIP's attention pool run at every position (as CRIS does), then ReLU as the release does
    (`relu=False`: the embeddings themselves, as pretraining contrasts them).

    The input is made contiguous and the projections are plain linear layers, so that bf16
    autocast does not turn them into batched matmuls (the release's bf16 slowdown).
    """
    b, c, h, w = x.shape
    pos = pool.positional_embedding[1:]
    old = int(round(pos.shape[0] ** 0.5))
    if (old, old) != (h, w):
        pos = pos.reshape(1, old, old, c).permute(0, 3, 1, 2)
        pos = F.interpolate(pos, size=(h, w), mode="bicubic", align_corners=False)
        pos = pos.flatten(2).transpose(1, 2)[0]
    tokens = (x.flatten(2).transpose(1, 2) + pos.to(x.dtype)).contiguous()  # (B, HW, C)
    heads = pool.num_heads
    q = F.linear(tokens, pool.q_proj.weight, pool.q_proj.bias)
    k = F.linear(tokens, pool.k_proj.weight, pool.k_proj.bias)
    v = F.linear(tokens, pool.v_proj.weight, pool.v_proj.bias)
    q, k, v = (z.view(b, h * w, heads, c // heads).transpose(1, 2) for z in (q, k, v))
    out = scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, h * w, c)
    out = F.linear(out, pool.c_proj.weight, pool.c_proj.bias).transpose(1, 2).reshape(b, -1, h, w)
    return F.relu(out) if relu else out


def _broadcast(x: torch.Tensor, n: int) -> torch.Tensor:
    """A batch of one image's features repeated for `n` sentences (no-op when sizes agree)."""
    if x.shape[0] == n:
        return x
    if x.shape[0] != 1:
        raise ValueError(f"{x.shape[0]} images for {n} sentences: give one image per sentence, or one image for all")
    return x.expand(n, *x.shape[1:]).contiguous(memory_format=_memory_format(x))


def _memory_format(x: torch.Tensor):
    if x.dim() == 4 and x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous():
        return torch.channels_last
    return torch.contiguous_format


class AdaptedBackbone(nn.Module):
    """A frozen CLIP with the VL-adapter at its fusion points.

    `clip` is frozen: no gradients, kept in eval mode whatever `.train()` is called with (unless
    `batchnorm="train"`, the release's behaviour, where its BatchNorm layers follow the mode).
    """

    def __init__(
        self,
        name: str = "r50",
        weights: str | None = None,
        image_size: int = 416,
        context_length: int = 17,
        adapter_dim: int = 64,
        adapter_heads: int = 4,
        adapter_ffn_dim: int = 128,
        adapter_dropout: float = 0.1,
        text_fusion_layers: list[int] | None = None,
        visual_fusion_layers: list[int] | None = None,
        train_position_embeddings: bool | None = None,
        batchnorm: str = "frozen",
        use_depth: bool = False,
        random_seed: int = 0,
        vit_release_layout: bool = False,
        fp16_rounding: bool = False,
        fusion: str = "vl_adapter",
        forward_layers: bool = True,
        finetune: bool = False,
    ):
        super().__init__()
        from .fusion_variants import FUSIONS, check_fusion

        if batchnorm not in ("frozen", "train"):
            raise ValueError(f"backbone.batchnorm must be 'frozen' or 'train', got {batchnorm!r}")
        check_fusion(fusion, forward_layers, use_depth)  # before the (slow) CLIP is built
        spec: BackboneSpec = get_backbone_spec(name)
        self.spec = spec
        self.context_length = context_length
        self.image_size = image_size
        self.batchnorm = batchnorm
        # The release's ViT reshapes its final forward-visual term from (tokens, batch, C) without
        # a permute, so its trained weights expect that scrambled term; imported ViT checkpoints
        # set this to reproduce their outputs (our own models add the term as laid out).
        self.vit_release_layout = bool(vit_release_layout)
        clip, identity = load_clip(spec.name, weights, image_size, context_length, random_seed, fp16_rounding)
        self.identity = BackboneIdentity(**{**identity.to_dict(), "batchnorm": batchnorm})
        self.finetune = bool(finetune)  # the paper's "full" row: the CLIP trains too (and is saved)
        clip.requires_grad_(self.finetune)
        if self.finetune and hasattr(clip, "logit_scale"):
            clip.logit_scale.requires_grad_(False)  # the contrastive temperature: unused here
        self.clip = clip
        self.fusion = fusion
        self.text_fusion_layers = tuple(text_fusion_layers or spec.text_fusion_layers)
        self.visual_fusion_layers = tuple(visual_fusion_layers or spec.visual_fusion_layers)
        n_text = len(clip.transformer.resblocks)
        if len(self.text_fusion_layers) != 3 or max(self.text_fusion_layers) > n_text or sorted(self.text_fusion_layers) != list(self.text_fusion_layers):
            raise ValueError(
                f"backbone.text_fusion_layers={list(self.text_fusion_layers)} must be 3 increasing block "
                f"indices in 1..{n_text} for {spec.name}"
            )
        if spec.kind == "vit":
            n_vis = len(clip.visual.transformer.resblocks)
            if len(self.visual_fusion_layers) != 3 or max(self.visual_fusion_layers) > n_vis:
                raise ValueError(f"backbone.visual_fusion_layers must be 3 block indices in 1..{n_vis}")
        self.shapes = self._compute_shapes(adapter_dim)
        text_dim = clip.transformer.width
        embed_dim = clip.text_projection.shape[1]
        if spec.kind == "resnet":
            vis_dims = [lvl.channels for lvl in self.shapes.levels[:2]] + [clip.visual.layer4[-1].conv3.out_channels]
            vis_strides = [8, 16, 32]
        else:
            vis_dims = [clip.visual.transformer.width] * 3
            vis_strides = [16, 16, 16]
        self.adapter = FUSIONS[fusion](
            kind=spec.kind, visual_dims=vis_dims, visual_strides=vis_strides, text_dim=text_dim, embed_dim=embed_dim,
            final_visual_stride=self.shapes.levels[-1].stride, dim=adapter_dim, heads=adapter_heads,
            ffn_dim=adapter_ffn_dim, dropout=adapter_dropout, grid_stride=16, use_depth=use_depth,
            forward_layers=forward_layers,
        )
        if train_position_embeddings is None:  # decoder only: nothing of the backbone trains
            train_position_embeddings = spec.trainable_position_embeddings and fusion != "none"
        if self.finetune:
            train_position_embeddings = False  # the CLIP's own tensors train
        self.train_position_embeddings = train_position_embeddings
        if train_position_embeddings:
            # The release trains these two CLIP tensors for ViT; as trainable copies they live with
            # the adapter (and its checkpoints) while the CLIP itself stays untouched.
            self.adapter.text_position_embedding = nn.Parameter(clip.positional_embedding.detach().clone())
            if spec.kind == "vit":
                self.adapter.visual_position_embedding = nn.Parameter(clip.visual.positional_embedding.detach().clone())
        self.train(True)

    # -- contract -------------------------------------------------------------------------
    def _compute_shapes(self, adapter_dim: int) -> BackboneShapes:
        clip = self.clip
        embed_dim = clip.text_projection.shape[1]
        if self.spec.kind == "resnet":
            layers = [clip.visual.layer2, clip.visual.layer3]
            levels = tuple(LevelShape(blk[-1].conv3.out_channels, s) for blk, s in zip(layers, (8, 16))) + (LevelShape(embed_dim, 32),)
        else:
            width = clip.visual.transformer.width
            levels = (LevelShape(width, 8), LevelShape(width, 16), LevelShape(embed_dim, 16))
        return BackboneShapes(levels, clip.transformer.width, embed_dim, adapter_dim, 16)

    def output_shapes(self) -> BackboneShapes:
        return self.shapes

    # -- frozen-ness -----------------------------------------------------------------------
    def train(self, mode: bool = True):
        super().train(mode)
        self.clip.eval()
        if mode and self.batchnorm == "train":
            for m in self.clip.modules():
                if isinstance(m, nn.modules.batchnorm._BatchNorm):
                    m.train()
        return self

    def image_prefix_frozen_reason(self) -> str | None:
        """Why `encode_image`'s output can change during training (None: it cannot, so it may be
        cached per image: `frame_cache_mb`)."""
        if self.finetune:
            return "backbone.finetune=true trains the CLIP"
        if self.batchnorm == "train":
            return "backbone.batchnorm=train updates the CLIP's BatchNorm statistics"
        if getattr(self.adapter, "visual_position_embedding", None) is not None:
            return "the ViT's visual position embeddings train (backbone.train_position_embeddings)"
        return None

    def persistent_backbone_buffers(self) -> list[str]:
        """CLIP tensors a checkpoint must carry: every one under full fine-tuning, else the
        BatchNorm statistics in the release's mode (none by default)."""
        if self.finetune:
            return list(self.clip.state_dict())
        if self.batchnorm != "train":
            return []
        return [n for n, _ in self.clip.named_buffers() if n.rsplit(".", 1)[-1] in ("running_mean", "running_var", "num_batches_tracked")]

    # -- forward ---------------------------------------------------------------------------
    def _text_embed(self, tokens: torch.Tensor) -> torch.Tensor:
        pos = getattr(self.adapter, "text_position_embedding", None)
        if pos is None:
            pos = self.clip.positional_embedding
        return self.clip.token_embedding(tokens) + pos[: tokens.shape[1]]

    def encode_image(self, image: torch.Tensor) -> torch.Tensor:
        """The text-independent start of the image path, up to the first fusion point (ResNet:
        stem, layer1, layer2; ViT: patches and the blocks before the first fusion). `forward`
        takes it back as `image_features`, so that one frame asked several questions, one after
        another, pays for it once (Predictor caches it per frame)."""
        visual = self.clip.visual
        if self.spec.kind == "resnet":
            return visual.layer2(visual.layer1(visual.stem(image)))
        x = visual.conv1(image)
        b = x.shape[0]
        x = x.flatten(2).transpose(1, 2)
        cls = visual.class_embedding.to(x.dtype).expand(b, 1, -1)
        pos = getattr(self.adapter, "visual_position_embedding", None)
        if pos is None:
            pos = visual.positional_embedding
        x = visual.ln_pre(torch.cat([cls, x], dim=1) + pos.to(x.dtype))
        vblocks = visual.transformer.resblocks
        for i in range(self.visual_fusion_layers[0]):
            x = vblocks[i](x)
        return x

    def forward(self, image: torch.Tensor, tokens: torch.Tensor, depth_tokens: torch.Tensor | None = None,
                image_features: torch.Tensor | None = None) -> BackboneOutput:
        """`image_features`: `encode_image(image)` computed earlier (the image is then only read
        for its size)."""
        if tokens.shape[1] > self.context_length:
            raise ValueError(f"tokens have length {tokens.shape[1]} > backbone.context_length={self.context_length}")
        if (depth_tokens is not None) != self.adapter.use_depth:
            raise ValueError("depth tokens given to a backbone built without depth, or missing for one built with it")
        clip = self.clip
        blocks = clip.transformer.resblocks
        txt = self._text_embed(tokens)
        mask = causal_mask(tokens.shape[1], txt.device, txt.dtype)
        prefix = self.encode_image(image) if image_features is None else image_features
        language = None
        if getattr(self.adapter, "language_first", False):
            # One-directional designs (PWAM) read the finished sentence at every fusion point, as
            # LAVT reads BERT's last layer: run the text tower first (the loop then skips it).
            txt = self._run_text(txt, blocks, mask, 0, len(blocks))
            language = self.clip.ln_final(txt)
        fwd = self._forward_resnet if self.spec.kind == "resnet" else self._forward_vit
        return fwd(prefix, image.shape[-2:], tokens, txt, mask, blocks, depth_tokens, language)

    def _run_text(self, txt, blocks, mask, start: int, stop: int):
        for i in range(start, stop):
            txt = blocks[i](txt, attn_mask=mask)
        return txt

    def _finish_text(self, txt, tokens, prev, blocks, mask, done: int):
        term = self.adapter.final_text(prev)
        if term is not None:
            txt = txt + term
        txt = self._run_text(txt, blocks, mask, done, len(blocks))
        words = self.clip.ln_final(txt)
        sentence = words[torch.arange(words.shape[0], device=words.device), tokens.argmax(dim=-1)] @ self.clip.text_projection
        return words, sentence

    def _forward_resnet(self, prefix, image_hw, tokens, txt, mask, blocks, depth, language=None):
        visual = self.clip.visual
        stages = [visual.layer2, visual.layer3, visual.layer4]
        # Up to the first fusion the image path does not see the text (`encode_image`): one
        # image asked about several sentences runs it once.
        vis = _broadcast(prefix, tokens.shape[0])
        pad = tokens == 0
        levels, prev, grid = [], None, None
        done = len(blocks) if language is not None else 0  # the text already ran (language first)
        for stage, stop in enumerate(self.text_fusion_layers):
            txt = self._run_text(txt, blocks, mask, done, stop)
            done = max(done, stop)
            if stage > 0:
                vis = stages[stage](vis)
            vis, txt, prev, grid = self.adapter.fuse(stage, vis, txt, depth, prev, pad_mask=pad, language=language)
            if stage < 2:
                levels.append(vis)
        final = dense_attention_pool(visual.attnpool, vis)
        term = self.adapter.final_visual(prev, grid)
        levels.append(final if term is None else final + term)
        words, sentence = self._finish_text(txt, tokens, prev, blocks, mask, done)
        return BackboneOutput(levels, words, pad, sentence)

    def _forward_vit(self, prefix, image_hw, tokens, txt, mask, blocks, depth, language=None):
        visual = self.clip.visual
        patch = visual.conv1.kernel_size[0]
        gh, gw, c = image_hw[0] // patch, image_hw[1] // patch, prefix.shape[-1]
        vblocks = visual.transformer.resblocks
        x = _broadcast(prefix, tokens.shape[0])  # `encode_image`: text-independent, once per image
        b = x.shape[0]
        pad = tokens == 0
        levels, prev, done_v = [], None, self.visual_fusion_layers[0]
        done_t = len(blocks) if language is not None else 0  # the text already ran (language first)
        for stage, (stop_t, stop_v) in enumerate(zip(self.text_fusion_layers, self.visual_fusion_layers)):
            txt = self._run_text(txt, blocks, mask, done_t, stop_t)
            for i in range(done_v, stop_v):
                x = vblocks[i](x)
            done_t, done_v = max(done_t, stop_t), stop_v
            x, txt, prev, _ = self.adapter.fuse(stage, x, txt, depth, prev, pad_mask=pad, language=language)
            if stage < 2:
                level = x[:, 1:].transpose(1, 2).reshape(b, c, gh, gw)
                if stage == 0:  # the release brings the first level to stride 8
                    level = F.interpolate(level, scale_factor=2, mode="bilinear")
                levels.append(level)
        for i in range(done_v, len(vblocks)):
            x = vblocks[i](x)
        x = visual.ln_post(x) @ visual.proj
        fwd = self.adapter.final_visual(prev, None)
        if fwd is None:
            final = x[:, 1:].transpose(1, 2).reshape(b, -1, gh, gw)
        elif self.vit_release_layout:
            term = fwd.transpose(0, 1)[1:].reshape(b, -1, gh, gw)  # as the release: no permute
            final = x[:, 1:].transpose(1, 2).reshape(b, -1, gh, gw) + term
        else:
            final = (x + fwd)[:, 1:].transpose(1, 2).reshape(b, -1, gh, gw)
        levels.append(final)
        words, sentence = self._finish_text(txt, tokens, prev, blocks, mask, done_t)
        return BackboneOutput(levels, words, pad, sentence)
