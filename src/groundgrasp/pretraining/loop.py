"""Contrastive pretraining of the mini CLIP on rendered scenes, and its zero-shot check.

The model is open_clip's own `CLIP` class (a ModifiedResNet image tower, a text transformer),
the loss open_clip's `ClipLoss`. Image embeddings are taken the way the adapters use the image
tower downstream: the attention pool run densely (every position a query), then

- the mean over positions, against the scene caption;
- the mask-weighted mean over an object's positions, against a description of that object
  (all objects of the batch) and against a referring expression (the objects of its scene);
- optionally (`position_weight`, 1.0 in the shipped recipe) the same object embedding classified
  among the nine position phrases ("an object on the left", ...): object descriptions and
  referring expressions rarely need a position word to tell their pair from the negatives, and
  a CLIP pretrained without this term (the file shipped until 2026-12-21) embeds "the mug on the left" and "the mug on the right" almost alike;
- optionally (`relation_weight`, 1.0 in the shipped recipe) one object per scene classified among
  the four relation sentences to a landmark ("the mug to the left of / to the right of / behind /
  in front of the bowl"), the downstream relation template: with the position term, these are
  what the ETOG quickstart still grounds worst.

Everything is counted in steps and drawn from generators seeded by (seed, step), so a seed
gives the same weight file on every run with the same thread count.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from open_clip.loss import ClipLoss

from ..backbones.frozen_clip import build_clip, write_weight_file
from ..backbones.specs import get_backbone_spec
from ..data.letterbox import letterbox_image, letterbox_mask
from ..data.tokenizer import tokenize
from ..modules.vl_adapter import causal_mask, dense_attention_pool
from ..sim.catalogue import CATALOGUE, COLOURS
from ..sim.language import CELL_PHRASES
from .pairs import (
    PRETRAIN_STREAM,
    PretrainScene,
    object_description,
    referring_expression,
    relation_pairs,
    relation_texts,
    render_pretraining_scenes,
    scene_caption,
)

log = logging.getLogger(__name__)


@dataclass
class PretrainConfig:
    arch: str = "mini"
    seed: int = 0
    scenes: int = 2400  # training scenes: stream indices 0 .. scenes-1
    heldout_scenes: int = 240  # zero-shot check: the next indices, never trained on
    steps: int = 800
    batch_size: int = 32
    lr: float = 1.0e-3
    weight_decay: float = 0.1
    warmup_steps: int = 100
    grad_clip: float = 1.0
    image_sizes: tuple[int, ...] = (224, 160, 128)  # cycled per step: the downstream quickstarts' sizes
    loss_weights: tuple[float, float, float] = (1.0, 1.0, 1.0)  # scene caption, object description, referring
    position_weight: float = 0.0  # the nine-way position term (0: none; conf/pretrain/mini.yaml, the shipped recipe: 1.0)
    relation_weight: float = 0.0  # the four-way relation term (0: none; conf/pretrain/mini.yaml, the shipped recipe: 1.0)
    bf16: bool | str = "auto"  # bf16 autocast; "auto": only where the CPU computes bf16 (else fp32)
    workers: int = 2
    threads: int = 2
    log_every: int = 50

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PretrainConfig:
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown pretraining option(s) {sorted(unknown)}; valid: {sorted(cls.__dataclass_fields__)}")
        d = dict(d)
        for k in ("image_sizes", "loss_weights"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)

    def __post_init__(self) -> None:
        if not isinstance(self.bf16, bool) and self.bf16 != "auto":
            raise ValueError(f"pretrain.bf16={self.bf16!r}: use true, false or auto")


def resolve_bf16(setting: bool | str) -> bool:
    """`pretrain.bf16`: true / false as given; "auto" is bf16 where the CPU computes it (AVX-512
    BF16 or AMX) and fp32 elsewhere. bf16 on a CPU without it is emulated: 20.6 s a pretraining
    step against 1.7 s in fp32 on an AVX2-only EPYC (README "The mini CLIP"); said, not silently run."""
    from ..training.run import cpu_has_bf16

    native = cpu_has_bf16()
    if setting == "auto":
        print(f"pretrain.bf16=auto: {bool(native)} (CPU bfloat16 arithmetic: {native})", flush=True)
        return bool(native)
    if setting is True and native is False:
        log.warning("pretrain.bf16=true on a CPU without bfloat16 arithmetic (no avx512_bf16 / amx_bf16 flag): "
                    "bf16 is emulated here and slower than fp32; pretrain.bf16=auto (or false) trains in fp32, "
                    "with slightly different numbers")
    return bool(setting)


# -- images and features --------------------------------------------------------------------

def letterbox_batch(scenes: list[PretrainScene], size: int) -> tuple[torch.Tensor, list[np.ndarray]]:
    """CLIP-normalised (B, 3, S, S) images and the letterboxed label maps (S, S), as the
    downstream datasets letterbox their images and masks."""
    images = [letterbox_image(s.rgb, size)[0] for s in scenes]
    labels = [letterbox_mask(s.labels, size) for s in scenes]
    return torch.from_numpy(np.stack(images)).contiguous(), labels  # NCHW: the layout the weights were trained in


def dense_image_embeddings(clip: torch.nn.Module, images: torch.Tensor) -> torch.Tensor:
    """(B, E, h, w): the attention pool at every position of the last stage, as the adapters
    use it downstream (there after a ReLU; here before it, an embedding needs its sign)."""
    v = clip.visual
    x = v.layer4(v.layer3(v.layer2(v.layer1(v.stem(images)))))
    return dense_attention_pool(v.attnpool, x, relu=False)


def region_embeddings(dense: torch.Tensor, labels: list[np.ndarray], wanted: list[list[int]]) -> torch.Tensor:
    """Mask-weighted means of `dense` for each (scene, object index) in `wanted`: (R, E).
    The masks are area-pooled to the feature grid, so a partly covered cell counts partly."""
    h, w = dense.shape[-2:]
    out = []
    for b, objs in enumerate(wanted):
        if not objs:
            continue
        lab = torch.from_numpy(labels[b]).long()
        masks = torch.stack([(lab == i + 1).float() for i in objs])[:, None]  # (n, 1, S, S)
        weights = F.adaptive_avg_pool2d(masks, (h, w)).flatten(1)  # (n, h*w)
        weights = weights / weights.sum(1, keepdim=True).clamp_min(1e-6)
        out.append(weights.to(dense.dtype) @ dense[b].flatten(1).T)
    return torch.cat(out) if out else dense.new_zeros(0, dense.shape[1])


def encode_text(clip: torch.nn.Module, texts: list[str]) -> torch.Tensor:
    """Normalised sentence embeddings (end-of-text token), the tokens cut to the longest text:
    short phrases then cost a third of the full 32-token context."""
    tokens = tokenize(texts, clip.context_length)
    length = int((tokens != 0).sum(1).max())
    tokens = tokens[:, :length]
    x = clip.token_embedding(tokens) + clip.positional_embedding[:length]
    mask = causal_mask(length, x.device, x.dtype)
    for block in clip.transformer.resblocks:
        x = block(x, attn_mask=mask)
    x = clip.ln_final(x)
    return F.normalize(x[torch.arange(len(texts)), tokens.argmax(dim=-1)] @ clip.text_projection, dim=-1)


# -- one batch of pairs ---------------------------------------------------------------------

@dataclass
class Batch:
    images: torch.Tensor
    labels: list[np.ndarray]
    captions: list[str]
    described: list[list[int]]  # per scene, the objects whose description is in `descriptions`
    descriptions: list[str]
    referred: list[list[int]]  # per scene, objects with a referring expression
    expressions: list[list[str]]
    described_cells: list[int]  # per description, its object's cell (an index into CELLS)
    # the relation term: per scene, [object index] or [] (no pair); per example its 4 sentences and answer
    related: list[list[int]] | None = None
    relation_sentences: list[str] | None = None
    relation_answers: list[int] | None = None


CELLS = list(CELL_PHRASES)  # the nine grid cells of sim.language, in its order
POSITION_TEXTS = [f"an object {CELL_PHRASES[c]}" for c in CELLS]


def make_batch(scenes: list[PretrainScene], size: int, rng: np.random.Generator,
               relation_rng: np.random.Generator | None = None) -> Batch:
    """The batch's texts, drawn from `rng`; with `relation_rng`, also one relation example per
    scene that has one, drawn from that generator alone (so the other texts stay the same)."""
    images, labels = letterbox_batch(scenes, size)
    captions = [scene_caption(s, rng) for s in scenes]
    seen: set[str] = set()
    described, descriptions, referred, expressions, cells = [], [], [], [], []
    for s, lab in zip(scenes, labels):
        present = set(np.unique(lab).tolist())  # an object cropped away by nothing: still check
        d_objs, r_objs, r_texts = [], [], []
        for r in s.referents:
            if r.index + 1 not in present:
                continue
            text = object_description(r, rng)
            if text not in seen:  # the same text twice in a batch would be its own negative
                seen.add(text)
                d_objs.append(r.index)
                descriptions.append(text)
                cells.append(CELLS.index(r.cell))
            expr = referring_expression(r, s, rng)
            if expr is not None and expr not in r_texts:
                r_objs.append(r.index)
                r_texts.append(expr)
        described.append(d_objs)
        referred.append(r_objs)
        expressions.append(r_texts)
    batch = Batch(images, labels, captions, described, descriptions, referred, expressions, cells)
    if relation_rng is not None:
        batch.related, batch.relation_sentences, batch.relation_answers = [], [], []
        for s, lab in zip(scenes, labels):
            pairs = relation_pairs(s, set(np.unique(lab).tolist()))
            if not pairs:
                batch.related.append([])
                continue
            obj, landmark, answer = pairs[int(relation_rng.integers(len(pairs)))]
            batch.related.append([obj])
            batch.relation_sentences += relation_texts(s, obj, landmark)
            batch.relation_answers.append(answer)
    return batch


def batch_losses(clip: torch.nn.Module, batch: Batch, loss_fn: ClipLoss, bf16: bool,
                 position: bool = False) -> dict[str, torch.Tensor]:
    """The contrastive terms of one batch; with `position`, also the nine-way position term;
    for a batch made with a relation generator, also the four-way relation term."""
    relation = batch.relation_sentences is not None
    scale = clip.logit_scale.exp()
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        dense = dense_image_embeddings(clip, batch.images)
        # captions are long, phrases short: encoded apart, each cut to its own longest
        text = torch.cat([encode_text(clip, batch.captions),
                          encode_text(clip, batch.descriptions + [t for ts in batch.expressions for t in ts])]).float()
        position_text = encode_text(clip, POSITION_TEXTS).float() if position else None
        relation_text = encode_text(clip, batch.relation_sentences).float() if relation and batch.relation_sentences else None
    dense = dense.float()
    nc, nd = len(batch.captions), len(batch.descriptions)
    scene_emb = F.normalize(dense.flatten(2).mean(-1), dim=-1)
    losses = {"caption": loss_fn(scene_emb, text[:nc], scale)}
    desc_emb = F.normalize(region_embeddings(dense, batch.labels, batch.described), dim=-1)
    losses["description"] = loss_fn(desc_emb, text[nc:nc + nd], scale)
    if position:  # each described object against the nine phrases, its own cell the answer
        target = torch.tensor(batch.described_cells, dtype=torch.long)
        losses["position"] = F.cross_entropy(scale * desc_emb @ position_text.T, target)
    if relation:  # each example's object against its four relation sentences to one landmark
        if relation_text is None:
            losses["relation"] = scale.new_zeros(())
        else:
            rel_emb = F.normalize(region_embeddings(dense, batch.labels, batch.related), dim=-1)
            logits = torch.einsum("ne,nke->nk", rel_emb, relation_text.view(len(rel_emb), 4, -1))
            losses["relation"] = F.cross_entropy(scale * logits, torch.tensor(batch.relation_answers, dtype=torch.long))
    ref_emb = F.normalize(region_embeddings(dense, batch.labels, batch.referred), dim=-1)
    ref_text = text[nc + nd:]
    per_scene, start = [], 0
    for objs in batch.referred:  # contrast within the scene only
        n = len(objs)
        if n >= 2:
            per_scene.append(loss_fn(ref_emb[start:start + n], ref_text[start:start + n], scale))
        start += n
    losses["referring"] = torch.stack(per_scene).mean() if per_scene else scale.new_zeros(())
    return losses


# -- zero-shot check ------------------------------------------------------------------------

@torch.no_grad()
def zero_shot_check(clip: torch.nn.Module, scenes: list[PretrainScene], size: int = 224, batch_size: int = 32) -> dict[str, float]:
    """Accuracy on held-out scenes' objects, each as its mask-pooled dense embedding:
    colour among the 10 colours ("a red object"), category among the catalogue ("a mug"), the
    grid cell among the nine position phrases ("an object on the left"), the relation to each
    landmark the relation template could name among its four sentences ("the mug to the left of
    the bowl", ...), and the referred object among its scene's objects for a unique referring
    expression; with the chance level of each (uniform for colour, category, position and
    relation, 1/objects for referring) and, for position and relation, the share of the commonest
    answer (objects sit in the middle more often, and the four relations are not equally common)."""
    was_training = clip.training
    clip.eval()
    colours = list(COLOURS)
    names = sorted({it.name for it in CATALOGUE})
    colour_text = encode_text(clip, [f"a {c} object" for c in colours])
    name_text = encode_text(clip, [f"a {n}" for n in names])
    position_text = encode_text(clip, POSITION_TEXTS)
    rng = np.random.default_rng(12345)
    hits = {"colour": [], "category": [], "position": [], "relation": [], "referring": []}
    relation_text: dict[tuple[str, str], torch.Tensor] = {}  # (object name, landmark name) -> (4, E)
    cells_seen, relations_seen = [], []
    chance_ref = []
    for i in range(0, len(scenes), batch_size):
        chunk = scenes[i:i + batch_size]
        images, labels = letterbox_batch(chunk, size)
        dense = dense_image_embeddings(clip, images).float()
        for b, s in enumerate(chunk):
            present = set(np.unique(labels[b]).tolist())
            objs = [r.index for r in s.referents if r.index + 1 in present]
            if not objs:
                continue
            emb = F.normalize(region_embeddings(dense[b:b + 1], labels[b:b + 1], [objs]), dim=-1)
            for e, k in zip(emb, objs):
                r = s.referents[k]
                hits["colour"].append(colours[int((colour_text @ e).argmax())] == r.colour)
                hits["category"].append(names[int((name_text @ e).argmax())] == r.name)
                hits["position"].append(CELLS[int((position_text @ e).argmax())] == r.cell)
                cells_seen.append(r.cell)
                expr = referring_expression(r, s, rng)
                if expr is not None and len(objs) >= 2:
                    t = encode_text(clip, [expr])[0]
                    hits["referring"].append(objs[int((emb @ t).argmax())] == k)
                    chance_ref.append(1.0 / len(objs))
            for obj, landmark, answer in relation_pairs(s, present):
                key = (s.referents[obj].name, s.referents[landmark].name)
                if key not in relation_text:
                    relation_text[key] = encode_text(clip, relation_texts(s, obj, landmark))
                hits["relation"].append(int((relation_text[key] @ emb[objs.index(obj)]).argmax()) == answer)
                relations_seen.append(answer)
    clip.train(was_training)
    return {
        "colour_accuracy": float(np.mean(hits["colour"])), "colour_chance": 1.0 / len(colours),
        "category_accuracy": float(np.mean(hits["category"])), "category_chance": 1.0 / len(names),
        "position_accuracy": float(np.mean(hits["position"])), "position_chance": 1.0 / len(CELLS),
        "position_commonest": max(cells_seen.count(c) for c in CELLS) / len(cells_seen),
        "relation_accuracy": float(np.mean(hits["relation"])) if hits["relation"] else float("nan"),
        "relation_chance": 0.25, "relation_pairs": len(hits["relation"]),
        "relation_commonest": max(map(relations_seen.count, range(4))) / len(relations_seen) if relations_seen else float("nan"),
        "referring_accuracy": float(np.mean(hits["referring"])) if hits["referring"] else float("nan"),
        "referring_chance": float(np.mean(chance_ref)) if chance_ref else float("nan"),
        "objects": len(hits["colour"]), "expressions": len(hits["referring"]),
    }


def format_zero_shot(name: str, z: dict[str, float]) -> str:
    return (f"{name}: colour {100 * z['colour_accuracy']:.1f}% (chance {100 * z['colour_chance']:.1f}%), "
            f"category {100 * z['category_accuracy']:.1f}% (chance {100 * z['category_chance']:.1f}%), "
            + (f"position {100 * z['position_accuracy']:.1f}% (chance {100 * z['position_chance']:.1f}%, "
               f"commonest cell {100 * z['position_commonest']:.1f}%), " if "position_accuracy" in z else "")
            + (f"relation {100 * z['relation_accuracy']:.1f}% (chance 25.0%, commonest relation "
               f"{100 * z['relation_commonest']:.1f}%, {z['relation_pairs']} pairs), " if "relation_accuracy" in z else "")
            + f"referring {100 * z['referring_accuracy']:.1f}% (chance {100 * z['referring_chance']:.1f}%) "
            f"on {z['objects']} held-out objects / {z['expressions']} expressions")


# -- the run --------------------------------------------------------------------------------

def _lr_factor(step: int, cfg: PretrainConfig) -> float:
    if step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def _param_groups(clip: torch.nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """open_clip_train's rule: no weight decay on gains, biases, embeddings' scale and norms."""
    decay, no_decay = [], []
    for n, p in clip.named_parameters():
        (no_decay if p.ndim < 2 or "bn" in n or "ln" in n or "logit_scale" in n else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def pretrain(cfg: PretrainConfig, out: str | Path, recipe: dict[str, Any] | None = None,
             progress: bool = True) -> dict[str, Any]:
    """Pretrain, check zero-shot, write `out` (safetensors) and its record `out`.json atomically.
    Returns the record (recipe, losses, zero-shot figures, SHA-256)."""
    t0 = time.monotonic()
    cfg = replace(cfg, bf16=resolve_bf16(cfg.bf16))  # the record holds the precision that ran
    torch.set_num_threads(cfg.threads)
    torch.set_flush_denormal(True)
    spec = get_backbone_spec(cfg.arch)
    if spec.kind != "resnet":
        raise ValueError(f"pretraining builds a ResNet CLIP; backbone {cfg.arch!r} is a {spec.kind}")
    train_scenes = render_pretraining_scenes(cfg.seed, 0, cfg.scenes, cfg.workers, progress)
    heldout = render_pretraining_scenes(cfg.seed, cfg.scenes, cfg.heldout_scenes, cfg.workers, progress)
    t_render = time.monotonic() - t0
    log.info("rendered %d training and %d held-out scenes in %.0f s", len(train_scenes), len(heldout), t_render)

    torch.manual_seed(cfg.seed)
    clip = build_clip(spec, max(cfg.image_sizes))
    random_zero_shot = zero_shot_check(clip, heldout)
    clip.train()
    opt = torch.optim.AdamW(_param_groups(clip, cfg.weight_decay), lr=cfg.lr, betas=(0.9, 0.98), eps=1e-6)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: _lr_factor(s, cfg))
    loss_fn = ClipLoss()
    history = []
    order_rng = np.random.default_rng([cfg.seed, 1])
    order = order_rng.permutation(len(train_scenes))
    pos = 0
    for step in range(cfg.steps):
        if pos + cfg.batch_size > len(order):
            order, pos = order_rng.permutation(len(train_scenes)), 0
        chunk = [train_scenes[i] for i in order[pos:pos + cfg.batch_size]]
        pos += cfg.batch_size
        relation_rng = np.random.default_rng([cfg.seed, 3, step]) if cfg.relation_weight > 0 else None
        batch = make_batch(chunk, cfg.image_sizes[step % len(cfg.image_sizes)], np.random.default_rng([cfg.seed, 2, step]),
                           relation_rng)
        losses = batch_losses(clip, batch, loss_fn, cfg.bf16, position=cfg.position_weight > 0)
        total = sum(w * losses[k] for w, k in zip(cfg.loss_weights, ("caption", "description", "referring")))
        if cfg.position_weight > 0:
            total = total + cfg.position_weight * losses["position"]
        if cfg.relation_weight > 0:
            total = total + cfg.relation_weight * losses["relation"]
        if not torch.isfinite(total):
            raise FloatingPointError(f"pretraining loss is {total.item()} at step {step}; lower pretrain.lr")
        opt.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(clip.parameters(), cfg.grad_clip)
        opt.step()
        sched.step()
        with torch.no_grad():
            clip.logit_scale.clamp_(0, math.log(100))  # as open_clip_train does
        if step % cfg.log_every == 0 or step == cfg.steps - 1:
            row = {"step": step, "loss": round(float(total.detach()), 4), **{k: round(float(v.detach()), 4) for k, v in losses.items()},
                   "lr": opt.param_groups[0]["lr"], "logit_scale": round(float(clip.logit_scale.detach().exp()), 2)}
            history.append(row)
            log.info("pretrain %s", row)
            if progress:
                print(f"step {step:5d}/{cfg.steps}  " + "  ".join(f"{k} {v}" for k, v in row.items() if k != "step"), flush=True)
    t_train = time.monotonic() - t0 - t_render
    clip.eval()
    # The file holds float16 tensors; check what a user will load, not the float32 originals.
    with torch.no_grad():
        for p_ in list(clip.parameters()) + [b for b in clip.buffers() if b.is_floating_point()]:
            p_.copy_(p_.half().float())
    zero_shot = zero_shot_check(clip, heldout)
    record = {
        "format": "groundgrasp-pretrained-clip", "format_version": 1,
        "arch": cfg.arch, "open_clip_config": spec.open_clip_config(),
        "recipe": {**(recipe or {}), "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(cfg).items()}},
        "dtype": "float16", "scenes_rendered": {"train": len(train_scenes), "heldout": len(heldout)},
        "scene_seeds": f"np.random.default_rng([{PRETRAIN_STREAM}, {cfg.seed}, index]), index 0..{cfg.scenes + cfg.heldout_scenes - 1}",
        "zero_shot": zero_shot, "zero_shot_random_init": random_zero_shot,
        "history": history, "seconds": {"render": round(t_render, 1), "train": round(t_train, 1)},
        "threads": cfg.threads, "torch": torch.__version__,
    }
    record["sha256"] = write_weight_file(clip.state_dict(), Path(out), record)
    print(format_zero_shot("zero-shot, random init", random_zero_shot))
    print(format_zero_shot("zero-shot, pretrained", zero_shot))
    print(f"wrote {out} (sha256 {record['sha256']}) and its record {Path(out).with_suffix('.json')}")
    return record
