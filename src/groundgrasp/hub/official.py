"""Import the official release's full-model checkpoints (hjy-u/ETOG, hjy-u/ETRG-RGS).

The release's `train.py` saves, every epoch, ``torch.save({'epoch', 'cur_iou', 'best_iou', 'prec',
['best_j_index', 'j_index',] 'state_dict', 'optimizer', 'scheduler'})`` where ``state_dict`` is
the DistributedDataParallel model's (every key starts with ``module.``; the model went through
``nn.SyncBatchNorm.convert_sync_batchnorm``, whose state dicts use BatchNorm's names). It holds
the whole model: the frozen CLIP under ``backbone.`` (OpenAI key names) and the trained parts.

    from groundgrasp.hub.official import load_official
    model = load_official("best_model.pth", weights="openai")      # ETOG or ETRG-A, detected

    # or step by step
    conv = convert_official_state_dict(read_official_checkpoint("best_model.pth"), task="rgs")
    model = create_model(**conv.config_overrides, weights="openai")
    load_converted(model, conv)

Mapping rules (release prefix -> ours; first match wins, ``N`` an index kept as is):

    bridger.fusion.N.self_attn.      backbone.adapter.blocks.N.attn.
    bridger.fusion.N.norm1.          backbone.adapter.blocks.N.norm.
    bridger.fusion.N.ffn.fc1./fc2.   backbone.adapter.blocks.N.ffn.0./ffn.3.
    bridger.zoom_in./zoom_out.       backbone.adapter.visual_down./visual_up.  (zoom_out.1: see below)
    bridger.linear1./linear2.        backbone.adapter.text_down./text_up.
    bridger.ln_v./ln_t./ln_d.        backbone.adapter.visual_norm./text_norm./depth_norm.
    bridger.last_conv./last_linear.  backbone.adapter.forward_visual./forward_text.
    visual_sent_fpn.conv0/1/2.       fusion.lateral.0/1/2.
    visual_sent_fpn.lang_proj0/1/2.  fusion.sentence_proj.0/1/2.
    visual_sent_fpn.convp4/3/2.      fusion.smooth.0/1/2.
    visual_sent_fpn.coordconv.0.     fusion.merge.
    decoder.layers.N.multihead_attn. decoder.layers.N.cross_attn.
    decoder.layers.N.norm1.          decoder.layers.N.ffn_norm.
    decoder.                         decoder.            (the other decoder names agree)
    proj.                            projector.          (+ the bias permutation below)
    resnet18.0./1.                   depth_encoder.conv1./bn1.      (ETRG-A's depth branch)
    resnet18.4./5./6./7.             depth_encoder.layer1./2./3./4.
    zoom_in.                         depth_encoder.project.
    backbone.positional_embedding         backbone.adapter.text_position_embedding   (ViT: trained)
    backbone.visual.positional_embedding  backbone.adapter.visual_position_embedding (ViT: trained)
    backbone.<...>.running_mean/var/num_batches_tracked
                                     backbone.clip.<...>  (ResNet: BatchNorm statistics, which the
                                                          release updates in train mode)
    backbone.<anything else>         dropped: the frozen CLIP (see `clip_state_dict`)

ETRG-A's MultiTaskProjector: the visual 1x1 conv gives its channel groups in our map order
(mask, quality, width, sin, cos), but the five biases at the end of the sentence projection
(``proj.txt``, weight rows and bias entries) come as (mask, quality, sin, cos, width): the importer
reorders those five output rows.

One layer differs in kind, not in function: on a ResNet the release's stride-16 write-back
``bridger.zoom_out.1`` is a 1x1, stride-1 ``ConvTranspose2d`` (weight ``(64, 1024, 1, 1)``: in, out),
ours ``backbone.adapter.visual_up.1`` a 1x1 ``Conv2d`` (``(1024, 64, 1, 1)``: out, in); the same map,
so the importer transposes that weight's first two dimensions (see ``RESNET_TRANSPOSED``).
"""

from __future__ import annotations

import json
import logging
import pickle
import re
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from ..backbones.specs import get_backbone_spec
from ..models.base import BACKBONE_PREFIX
from ..models.etrg import PROJECTOR_MAPS

__all__ = [
    "ConversionError",
    "OfficialCheckpointError",
    "OfficialConversion",
    "RELEASE_BIAS_ORDER",
    "RESNET_TRANSPOSED",
    "RULES",
    "clip_state_dict",
    "convert_official_state_dict",
    "load_converted",
    "load_official",
    "read_official_checkpoint",
]

RELEASE_BACKBONE = "backbone."  # the release's frozen CLIP (OpenAI key names below it)
DDP_PREFIX = "module."
CONTAINER_KEYS = ("state_dict", "model")  # train.py saves 'state_dict'
# What every ETOG / ETRG-RGS checkpoint has: the adapter, the FPN, the pixel-words decoder, the projector.
REQUIRED_PREFIXES = ("bridger.", "visual_sent_fpn.", "decoder.", "proj.")
RELEASE_BIAS_ORDER = ("mask", "quality", "sin", "cos", "width")  # MultiTaskProjector's bias[:, i]
BN_BUFFERS = ("running_mean", "running_var", "num_batches_tracked")
# The release's configs (config/refcoco/bridge_*.yaml, config/OCID-VLG/etrg_*.yaml): what the
# tensors' shapes cannot tell.
RELEASE_IMAGE_SIZE = 416
RELEASE_CONTEXT = {"res": 17, "rgs": 20}
RELEASE_ADAPTER_HEADS = 4  # TRAIN.nhead
RELEASE_DECODER_HEADS = 8  # TRAIN.num_head

# (release-key regex, our replacement): matched at the start of the key, the rest kept.
RULES: tuple[tuple[str, str], ...] = (
    # the bi-directional VL adapter ("Bridger_SA_RN_fwd" / "Bridger_SA_RN_depth" / "Bridger_SA_ViT")
    (r"bridger\.fusion\.(\d+)\.self_attn\.", r"backbone.adapter.blocks.\1.attn."),
    (r"bridger\.fusion\.(\d+)\.norm1\.", r"backbone.adapter.blocks.\1.norm."),
    (r"bridger\.fusion\.(\d+)\.ffn\.fc1\.", r"backbone.adapter.blocks.\1.ffn.0."),
    (r"bridger\.fusion\.(\d+)\.ffn\.fc2\.", r"backbone.adapter.blocks.\1.ffn.3."),
    (r"bridger\.zoom_in\.", "backbone.adapter.visual_down."),
    (r"bridger\.zoom_out\.", "backbone.adapter.visual_up."),
    (r"bridger\.linear1\.", "backbone.adapter.text_down."),
    (r"bridger\.linear2\.", "backbone.adapter.text_up."),
    (r"bridger\.ln_v\.", "backbone.adapter.visual_norm."),
    (r"bridger\.ln_t\.", "backbone.adapter.text_norm."),
    (r"bridger\.ln_d\.", "backbone.adapter.depth_norm."),
    (r"bridger\.last_conv\.", "backbone.adapter.forward_visual."),
    (r"bridger\.last_linear\.", "backbone.adapter.forward_text."),
    # pixel-sentence fusion (FPN / FPN_vit)
    (r"visual_sent_fpn\.conv0\.", "fusion.lateral.0."),
    (r"visual_sent_fpn\.conv1\.", "fusion.lateral.1."),
    (r"visual_sent_fpn\.conv2\.", "fusion.lateral.2."),
    (r"visual_sent_fpn\.lang_proj([012])\.", r"fusion.sentence_proj.\1."),
    (r"visual_sent_fpn\.convp4\.", "fusion.smooth.0."),
    (r"visual_sent_fpn\.convp3\.", "fusion.smooth.1."),
    (r"visual_sent_fpn\.convp2\.", "fusion.smooth.2."),
    (r"visual_sent_fpn\.coordconv\.0\.", "fusion.merge."),
    # pixel-words decoder (TransformerDecoder)
    (r"decoder\.layers\.(\d+)\.multihead_attn\.", r"decoder.layers.\1.cross_attn."),
    (r"decoder\.layers\.(\d+)\.norm1\.", r"decoder.layers.\1.ffn_norm."),
    (r"decoder\.", "decoder."),
    # dynamic-kernel projector (Projector / MultiTaskProjector)
    (r"proj\.", "projector."),
    # ETRG-A's depth branch: Sequential(*resnet18.children()[:-2]) with a new first conv, then a 1x1 conv
    (r"resnet18\.0\.", "depth_encoder.conv1."),
    (r"resnet18\.1\.", "depth_encoder.bn1."),
    (r"resnet18\.4\.", "depth_encoder.layer1."),
    (r"resnet18\.5\.", "depth_encoder.layer2."),
    (r"resnet18\.6\.", "depth_encoder.layer3."),
    (r"resnet18\.7\.", "depth_encoder.layer4."),
    (r"zoom_in\.", "depth_encoder.project."),
)
_RULES = tuple((re.compile(p), r) for p, r in RULES)
# ViT: the release trains CLIP's two position embeddings; ours keeps trainable copies in the adapter.
VIT_RULES = {
    "backbone.positional_embedding": "backbone.adapter.text_position_embedding",
    "backbone.visual.positional_embedding": "backbone.adapter.visual_position_embedding",
}
# ResNet: release 1x1 stride-1 ConvTranspose2d weights (in, out, 1, 1) that are 1x1 Conv2d (out, in, 1, 1) here
RESNET_TRANSPOSED = ("bridger.zoom_out.1.weight",)

log = logging.getLogger(__name__)


class OfficialCheckpointError(RuntimeError):
    """An official checkpoint that cannot be read, or is not an ETOG / ETRG-RGS one."""


class ConversionError(OfficialCheckpointError):
    """A release state dict that does not map completely onto the matching groundgrasp model."""


@dataclass
class OfficialConversion:
    """The result of `convert_official_state_dict`."""

    task: str  # "res" (ETOG) or "rgs" (ETRG-A)
    arch: str  # our backbone name: "r50", "r101", "vitb16"
    depth: bool  # ETRG-A's depth branch present
    config_overrides: dict[str, Any]  # create_model(**config_overrides, weights=...) rebuilds the model
    state_dict: dict[str, torch.Tensor]  # our keys: trainable modules (+ backbone BN statistics)
    dropped: list[str]  # release keys dropped: the frozen CLIP
    mapping: dict[str, str] = field(default_factory=dict)  # release key -> our key, for every kept tensor

    @property
    def architecture(self) -> str:
        name = {"res": "ETOG", "rgs": "ETRG-A"}[self.task]
        return f"{name} on {self.arch}" + (" with depth" if self.depth else "")


# -- reading ------------------------------------------------------------------------------------
def _few(keys, n: int = 5) -> str:
    keys = list(keys)
    more = f" ... ({len(keys)} in all)" if len(keys) > n else ""
    return ", ".join(map(str, keys[:n])) + more


def _unwrap(obj: Any, source: str) -> dict[str, torch.Tensor]:
    """The model state dict inside a loaded checkpoint, without the DDP prefix, checked to be a
    release ETOG / ETRG-RGS state dict of tensors."""
    if not isinstance(obj, Mapping):
        raise OfficialCheckpointError(f"{source} does not hold a dict (got {type(obj).__name__})")
    if "groundgrasp" in obj:
        raise OfficialCheckpointError(
            f"{source} is a groundgrasp checkpoint already (it has a 'groundgrasp' record); load it directly"
        )
    for key in CONTAINER_KEYS:
        if isinstance(obj.get(key), Mapping):
            obj = obj[key]
            break
    bad = [f"{k} ({type(v).__name__})" for k, v in obj.items() if not isinstance(v, torch.Tensor)]
    if bad or not obj:
        top = _few(obj.keys()) if obj else "nothing"
        raise OfficialCheckpointError(
            f"{source} does not hold a state dict of tensors under {' or '.join(map(repr, CONTAINER_KEYS))} "
            f"or at its top level: found {top}" + (f"; non-tensor entries: {_few(bad)}" if bad else "")
        )
    sd: dict[str, torch.Tensor] = {}
    for k, v in obj.items():
        name = k.removeprefix(DDP_PREFIX)
        if name in sd:
            raise OfficialCheckpointError(f"{source}: key {k!r} clashes with {name!r} once the '{DDP_PREFIX}' prefix is removed")
        sd[name] = v
    missing = [p for p in REQUIRED_PREFIXES if not any(k.startswith(p) for k in sd)]
    if missing:
        raise OfficialCheckpointError(
            f"{source} is not recognisably an official ETOG / ETRG-RGS checkpoint: expected keys under "
            f"{', '.join(repr(p + '*') for p in REQUIRED_PREFIXES)} (after an optional '{DDP_PREFIX}'), "
            f"none under {', '.join(repr(p + '*') for p in missing)}; its keys: {_few(sd)}"
        )
    return sd


def _refusal(e: Exception) -> str:
    """The line of torch's weights-only error that names what was refused."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    named = [ln for ln in lines if "Unsupported" in ln or "GLOBAL" in ln]
    return (named or lines or [type(e).__name__])[0][:200]


def read_official_checkpoint(path: str | Path) -> dict[str, torch.Tensor]:
    """Read a release checkpoint (`train.py`'s dict, a bare state dict, or {'model': ...}) with the
    safe unpickler (`weights_only=True`); returns its model state dict without `module.`."""
    path = Path(path)
    if not path.is_file():
        raise OfficialCheckpointError(f"official checkpoint {str(path)!r} does not exist")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        if "weights only" in str(e).lower():
            raise OfficialCheckpointError(
                f"{path} holds Python objects other than tensors and plain containers, which the safe "
                "loader (torch.load(weights_only=True)) refuses to unpickle; an official checkpoint does "
                "not need any. If you trust the file, re-save only its tensors (torch.save(ckpt['state_dict'], ...)) "
                f"and import that. ({_refusal(e)})"
            ) from e
        raise OfficialCheckpointError(f"{path} is not a torch checkpoint or is corrupt ({e})") from e
    except Exception as e:
        raise OfficialCheckpointError(
            f"cannot read official checkpoint {path}: truncated, corrupt or not a torch file "
            f"({type(e).__name__}: {str(e)[:200]})"
        ) from e
    return _unwrap(obj, str(path))


def clip_state_dict(release_sd: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The release checkpoint's CLIP (`backbone.*`) under OpenAI / open_clip key names.

    It was frozen in training, so it should equal the pristine OpenAI weights (saved in fp32
    after an fp16 round trip) except for the tensors the release does change: BatchNorm running
    statistics of a ResNet (train-mode BN) and, for ViT, the two position embeddings (trained;
    the visual one resized to the 416 px grid).
    """
    sd = _unwrap(release_sd, "the release state dict")
    return {k.removeprefix(RELEASE_BACKBONE): v for k, v in sd.items() if k.startswith(RELEASE_BACKBONE)}


# -- detection ----------------------------------------------------------------------------------
def _blocks(sd: Mapping[str, torch.Tensor], prefix: str) -> int:
    return len({k[len(prefix):].split(".")[0] for k in sd if k.startswith(prefix)})


def _detect_arch(sd: Mapping[str, torch.Tensor]) -> str:
    if "backbone.visual.proj" in sd and "backbone.visual.conv1.weight" in sd:
        w = sd["backbone.visual.conv1.weight"]
        if tuple(w.shape[:1]) + tuple(w.shape[-1:]) == (768, 16):
            return "vitb16"
        raise ConversionError(f"the checkpoint's CLIP is a ViT of width {w.shape[0]}, patch {w.shape[-1]}; only ViT-B/16 is supported")
    if "backbone.visual.layer1.0.conv1.weight" in sd:
        blocks = tuple(_blocks(sd, f"backbone.visual.layer{i}.") for i in (1, 2, 3, 4))
        known = {(3, 4, 6, 3): "r50", (3, 4, 23, 3): "r101"}
        if blocks not in known:
            raise ConversionError(f"the checkpoint's CLIP is a ResNet with blocks {blocks}; known: {known}")
        return known[blocks]
    # No CLIP in the file: the adapter's shapes still tell ViT-B/16, RN50 (embed 1024), RN101 (512).
    down, last = sd.get("bridger.zoom_in.0.weight"), sd.get("bridger.last_conv.weight")
    if down is not None and last is not None:
        if down.ndim == 2:
            return "vitb16"
        if last.shape[0] in (1024, 512):
            return {1024: "r50", 512: "r101"}[last.shape[0]]
        raise ConversionError(f"the checkpoint has no CLIP and an adapter output of {last.shape[0]} channels; pass backbone=")
    raise ConversionError("cannot tell the checkpoint's CLIP architecture (no backbone.visual.* or bridger.* keys); pass backbone=")


def _detect_task(sd: Mapping[str, torch.Tensor]) -> str:
    vis = sd.get("proj.vis.4.weight")
    if vis is None:
        raise ConversionError("the checkpoint has no projector output conv 'proj.vis.4.weight'; cannot tell ETOG from ETRG-RGS")
    maps = vis.shape[0] // vis.shape[1]
    if maps not in (1, len(PROJECTOR_MAPS)):
        raise ConversionError(f"the projector gives {maps} maps (proj.vis.4.weight {tuple(vis.shape)}); ETOG has 1, ETRG-RGS {len(PROJECTOR_MAPS)}")
    return "res" if maps == 1 else "rgs"


def _infer_sizes(sd: Mapping[str, torch.Tensor]) -> dict[str, Any]:
    def shape(key: str, dim: int = 0) -> int:
        if key not in sd:
            raise ConversionError(f"the checkpoint lacks {key!r}, needed to size the model")
        return int(sd[key].shape[dim])

    return {
        "adapter_dim": shape("bridger.ln_v.0.weight"),
        "adapter_heads": RELEASE_ADAPTER_HEADS,
        "adapter_ffn_dim": shape("bridger.fusion.0.ffn.fc1.weight"),
        "dim": shape("decoder.norm.weight"),
        "decoder_layers": _blocks(sd, "decoder.layers."),
        "decoder_heads": RELEASE_DECODER_HEADS,
        "decoder_ffn_dim": shape("decoder.layers.0.ffn.0.weight"),
    }


# -- conversion ---------------------------------------------------------------------------------
def _map_key(key: str) -> str | None:
    for pattern, repl in _RULES:
        m = pattern.match(key)
        if m:
            return m.expand(repl) + key[m.end():]
    return None


def _expected_state(overrides: dict[str, Any]) -> dict[str, torch.Tensor]:
    """Our model's checkpointed tensors (keys, shapes, dtypes), from a build on the meta device."""
    from ..factory import create_model

    clip_log = logging.getLogger("groundgrasp.backbones.frozen_clip")
    level = clip_log.level
    clip_log.setLevel(logging.ERROR)  # the RANDOM-weights warning means nothing here
    try:
        with warnings.catch_warnings(), torch.device("meta"):
            warnings.simplefilter("ignore")
            model = create_model(**overrides, weights=None)
    finally:
        clip_log.setLevel(level)
    return model.trainable_state_dict()


def _projector_rows(task: str) -> list[int] | None:
    if task != "rgs":
        return None
    return [RELEASE_BIAS_ORDER.index(m) for m in PROJECTOR_MAPS]


def convert_official_state_dict(
    release_sd: Mapping[str, torch.Tensor],
    task: str | None = None,
    backbone: str | None = None,
    context_length: int | None = None,
    image_size: int | None = None,
) -> OfficialConversion:
    """Map a release state dict (as `read_official_checkpoint` returns, or a whole loaded
    checkpoint) onto groundgrasp's keys.

    `task` ("res" | "rgs") and `backbone` are detected from the keys and shapes when not given
    (and checked when given). `context_length` / `image_size` default to the release's configs
    (17 for RefCOCO, 20 for OCID-VLG; 416 px). Every release key is either mapped or dropped as
    frozen CLIP, every tensor our model checkpoints is covered, shapes agree; else ConversionError.
    """
    sd = _unwrap(release_sd, "the release state dict")
    found_task = _detect_task(sd)
    if task is not None and task != found_task:
        raise ConversionError(f"task={task!r} given, but the checkpoint's projector is {'ETOG' if found_task == 'res' else 'ETRG-RGS'}'s ({found_task!r})")
    task = found_task
    arch = _detect_arch(sd)
    if backbone is not None:
        given = get_backbone_spec(backbone).name
        if arch != given:
            raise ConversionError(f"backbone={backbone!r} given, but the checkpoint was trained on {arch}")
    spec = get_backbone_spec(arch)
    depth = any(k.startswith("resnet18.") for k in sd)

    if image_size is None:
        image_size = RELEASE_IMAGE_SIZE
        pos = sd.get("backbone.visual.positional_embedding")
        if spec.kind == "vit" and pos is not None:
            image_size = int(round((pos.shape[0] - 1) ** 0.5)) * 16
    overrides: dict[str, Any] = {
        "task": task,
        "backbone": arch,
        "image_size": image_size,
        "context_length": context_length or RELEASE_CONTEXT[task],
        **_infer_sizes(sd),
    }
    if spec.kind == "resnet":
        overrides["batchnorm"] = "train"  # the release's frozen ResNet BN ran in train mode
    else:  # its ViT adds the last forward-visual term in its own (scrambled) layout: reproduce it
        overrides["vit_release_layout"] = True
    if task == "rgs":
        overrides.update(depth=depth, depth_weights=None)  # the depth branch comes from the checkpoint

    out: dict[str, torch.Tensor] = {}
    mapping: dict[str, str] = {}
    source: dict[str, str] = {}  # our key -> release key
    dropped: list[str] = []
    unmapped: list[str] = []
    for key, value in sd.items():
        if key.startswith(RELEASE_BACKBONE):
            if spec.kind == "vit" and key in VIT_RULES:
                ours = VIT_RULES[key]
            elif spec.kind == "resnet" and key.rsplit(".", 1)[-1] in BN_BUFFERS:
                ours = BACKBONE_PREFIX + key.removeprefix(RELEASE_BACKBONE)
            else:
                dropped.append(key)
                continue
        else:
            ours = _map_key(key)
            if ours is None:
                unmapped.append(key)
                continue
        if ours in out:
            raise ConversionError(f"release keys {source[ours]!r} and {key!r} both map to {ours!r}")
        if spec.kind == "resnet" and key in RESNET_TRANSPOSED:
            if value.ndim != 4 or tuple(value.shape[-2:]) != (1, 1):
                raise ConversionError(f"{key!r} should be a 1x1 ConvTranspose2d weight, got shape {tuple(value.shape)}")
            value = value.transpose(0, 1).contiguous()
        mapping[key], source[ours] = ours, key
        out[ours] = value
    if unmapped:
        raise ConversionError(f"{len(unmapped)} release keys match no conversion rule: {_few(unmapped)}")

    expected = _expected_state(overrides)
    unexpected = [k for k in out if k not in expected]
    missing = [k for k in expected if k not in out]
    if unexpected or missing:
        parts = []
        if unexpected:
            parts.append(f"{len(unexpected)} converted keys our {task}/{arch} model does not have: "
                         + _few(f"{k} (from {source[k]})" for k in unexpected))
        if missing:
            hint = " (the checkpoint carries no backbone BatchNorm statistics)" if any(k.startswith(BACKBONE_PREFIX) for k in missing) else ""
            parts.append(f"{len(missing)} of our model's keys not in the checkpoint{hint}: {_few(missing)}")
        raise ConversionError("; ".join(parts))
    for key, value in out.items():
        want = expected[key]
        if tuple(value.shape) != tuple(want.shape):
            note = " (after transposing it as a 1x1 ConvTranspose2d weight)" if source[key] in RESNET_TRANSPOSED else ""
            raise ConversionError(
                f"shape mismatch: release {source[key]!r} {tuple(sd[source[key]].shape)}{note} vs our {key!r} {tuple(want.shape)}"
            )
        # float64 is kept (benchmarks/parity_training.py maps float64 gradients through here);
        # load_state_dict copies into the model's own dtype in any case
        if value.dtype != want.dtype and not (value.dtype == torch.float64 and want.dtype == torch.float32):
            out[key] = value.to(want.dtype)

    rows = _projector_rows(task)
    if rows is not None:
        n = len(rows)
        for name in ("projector.txt.weight", "projector.txt.bias"):
            t = out[name].clone()
            t[-n:] = out[name][-n:][rows]
            out[name] = t
    # ordered as our model's state dict
    state = {k: out[k] for k in expected}
    return OfficialConversion(task, arch, depth, overrides, state, dropped, mapping)


# -- loading ------------------------------------------------------------------------------------
def load_converted(model: torch.nn.Module, conversion: OfficialConversion | Mapping[str, torch.Tensor]) -> torch.nn.Module:
    """Load a conversion into a groundgrasp model; everything but its frozen CLIP must be covered
    (the CLIP's BatchNorm statistics too, in `batchnorm="train"` mode)."""
    state = conversion.state_dict if isinstance(conversion, OfficialConversion) else dict(conversion)
    own = model.state_dict()
    keep = {BACKBONE_PREFIX + n for n in model.backbone.persistent_backbone_buffers()}
    needed = [k for k in own if not k.startswith(BACKBONE_PREFIX) or k in keep]
    missing = [k for k in needed if k not in state]
    unexpected = [k for k in state if k not in own]
    wrong = [f"{k}: {tuple(state[k].shape)} vs {tuple(own[k].shape)}" for k in state if k in own and state[k].shape != own[k].shape]
    if missing or unexpected or wrong:
        raise ConversionError(
            "the converted state does not fit this model: "
            + "; ".join(
                f"{what} {_few(keys)}"
                for what, keys in (("missing", missing), ("unexpected", unexpected), ("other shapes", wrong))
                if keys
            )
        )
    result = model.load_state_dict(state, strict=False)
    assert not result.unexpected_keys and set(result.missing_keys) <= set(own) - set(needed)
    return model


def load_official(path: str | Path, weights: str | None = "openai", **overrides: Any) -> torch.nn.Module:
    """Read, convert and load an official checkpoint into a new groundgrasp model (in eval mode).

    `weights` is the frozen CLIP ("openai", a local file, or None for random weights: tests);
    `overrides` go to `create_model` after the detected settings (e.g. context_length).
    """
    from ..factory import create_model

    conversion = convert_official_state_dict(
        read_official_checkpoint(path),
        context_length=overrides.pop("context_length", None),
        image_size=overrides.pop("image_size", None),
    )
    model = create_model(**{**conversion.config_overrides, **overrides}, weights=weights)
    load_converted(model, conversion)
    log.info("imported %s from %s (%d tensors, %d frozen CLIP tensors dropped)",
             conversion.architecture, path, len(conversion.state_dict), len(conversion.dropped))
    return model.eval()


def convert_official_checkpoint(
    path: str | Path,
    directory: str | Path,
    task: str | None = None,
    backbone: str | None = None,
    dtype: str = "float32",
    metrics: dict[str, Any] | None = None,
) -> Path:
    """An official hjy-u/ETOG or hjy-u/ETRG-RGS `.pth` -> an artifact folder: the trainable
    modules and (ResNets) the backbone BatchNorm statistics, without the frozen CLIP. The model
    is rebuilt on a random CLIP only to check every tensor; the artifact records OpenAI CLIP
    weights, which the release trained on."""
    from ..backbones.frozen_clip import BackboneIdentity, clip_fingerprint
    from ..factory import create_model
    from .artifact import artifact_tensors, decoding_record, write_artifact

    path = Path(path)
    release_sd = read_official_checkpoint(path)
    conversion = convert_official_state_dict(release_sd, task=task, backbone=backbone)
    model = create_model(**conversion.config_overrides, weights=None)
    load_converted(model, conversion)
    ident = model.identity
    # The checkpoint holds the CLIP it was trained with (OpenAI's, after the release's float16
    # round trip): its fingerprint lets a later load onto any copy of those weights, in any file
    # format, know that they are the same, and warn only when they are not.
    identity = BackboneIdentity(ident.arch, ident.image_size, ident.context_length, "openai", None, ident.batchnorm,
                                content_sha256=clip_fingerprint(clip_state_dict(release_sd)), fp16_rounding=True)
    config = json.loads(json.dumps(model.config))
    config["backbone"]["weights"] = "openai"
    config["backbone"]["fp16_rounding"] = True  # the release rounds its CLIP so; a no-op for OpenAI's files
    return write_artifact(
        directory, artifact_tensors(model, dtype), task=model.task, model_class=type(model).__name__,
        model_config=config, identity=identity.to_dict(),
        backbone_buffers=model.backbone.persistent_backbone_buffers(),
        trainable_parameters=model.parameter_summary()["trainable"], metrics=metrics, dtype=dtype,
        source=f"official release checkpoint {path.name} ({conversion.architecture}), converted by groundgrasp",
        decoding=decoding_record(model.task, None),  # the release ranks grasps by quality alone
        notes=f"Converted from {path.name}: {len(conversion.state_dict)} tensors kept, {len(conversion.dropped)} "
              "frozen CLIP tensors dropped. Metrics, if any, were supplied at conversion time.",
    )
