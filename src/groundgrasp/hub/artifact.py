"""Shareable adapter artifacts, after PEFT's layout: a folder with

    adapter_config.json         what rebuilds the trainable modules, the backbone identity, metrics
    adapter_model.safetensors   adapter, decoder, depth-branch tensors (+ backbone BatchNorm
                                statistics for models trained in the release's BatchNorm mode)
    README.md                   a generated model card

Loading never unpickles: JSON and safetensors only. Everything is checked (config fields,
tensor names and shapes) before the frozen CLIP is built, so a bad artifact fails fast and
nothing is half-loaded.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from .. import __version__
from ..backbones.frozen_clip import BackboneIdentity
from ..checkpoint import META_KEY, CheckpointError, check_identity
from ..models.base import BACKBONE_PREFIX, GroundingModel

CONFIG_NAME = "adapter_config.json"
WEIGHTS_NAME = "adapter_model.safetensors"
CARD_NAME = "README.md"
FORMAT = "groundgrasp-adapter"
FORMAT_VERSION = 1
TASK_TITLES = {"res": "ETOG (referring expression segmentation)", "rgs": "ETRG-A (referring grasp synthesis)",
               "rga": "ETRG-B (referring grasp affordance)", "backbone": "adapted CLIP backbone"}


class ArtifactError(RuntimeError):
    """An artifact folder that cannot be saved or loaded; the message names the file at fault."""


@dataclass(frozen=True)
class ArtifactInfo:
    """adapter_config.json, parsed and checked."""

    path: Path
    task: str
    model_config: dict[str, Any]
    identity: BackboneIdentity
    backbone_buffers: tuple[str, ...]
    metrics: dict[str, Any]
    dtype: str
    raw: dict[str, Any]
    decoding: dict[str, Any] = dataclasses.field(default_factory=dict)  # how the run evaluated it (`decoding_record`)


DECODING_OPTIONS = ("grasps_on_predicted_mask",)  # what `decoding` may record, each a bool


def decoding_record(task: str, metrics: dict[str, Any] | None) -> dict[str, Any]:
    """The decoding options a run evaluated with (its `task.metrics`), for `predict` to default to:
    an ETRG-A quickstart checkpoint then ranks its grasps as its evaluation did."""
    if task != "rgs":
        return {}
    return {"grasps_on_predicted_mask": bool((metrics or {}).get("grasps_on_predicted_mask", False))}


# -- saving -------------------------------------------------------------------------------------
def artifact_tensors(model: GroundingModel, dtype: str = "float32") -> dict[str, torch.Tensor]:
    """The tensors an artifact stores: `trainable_state_dict()`, optionally floats in bf16."""
    if dtype not in ("float32", "bfloat16"):
        raise ValueError(f"dtype={dtype!r}: artifacts store float32 or bfloat16 tensors")
    out = {}
    for k, v in model.trainable_state_dict().items():
        v = v.detach().cpu()
        if dtype == "bfloat16" and v.is_floating_point() and "running_" not in k:
            v = v.to(torch.bfloat16)  # BatchNorm statistics stay fp32: they are tiny and sensitive
        out[k] = v.contiguous()
    return out


def save_artifact(
    model: GroundingModel,
    directory: str | Path,
    metrics: dict[str, Any] | None = None,
    dtype: str = "float32",
    source: str | None = None,
    notes: str | None = None,
    decoding: dict[str, Any] | None = None,
) -> Path:
    """Write `model` as an artifact folder (see `write_artifact`); `decoding` defaults to the one
    the model was loaded with (`model.recorded_decoding`), if any."""
    return write_artifact(
        directory, artifact_tensors(model, dtype), task=model.task, model_class=type(model).__name__,
        model_config=model.config, identity=model.identity.to_dict(),
        backbone_buffers=model.backbone.persistent_backbone_buffers(),
        trainable_parameters=model.parameter_summary()["trainable"], metrics=metrics, dtype=dtype,
        source=source, notes=notes,
        decoding=decoding if decoding is not None else getattr(model, "recorded_decoding", None),
    )


def write_artifact(
    directory: str | Path,
    tensors: dict[str, torch.Tensor],
    *,
    task: str,
    model_class: str,
    model_config: dict[str, Any],
    identity: dict[str, Any],
    backbone_buffers: list[str],
    trainable_parameters: int,
    metrics: dict[str, Any] | None = None,
    dtype: str = "float32",
    source: str | None = None,
    notes: str | None = None,
    decoding: dict[str, Any] | None = None,
) -> Path:
    """Write an artifact folder. It is staged next to its destination and renamed into place, so
    an interrupted save never leaves a half-written artifact (an existing one is replaced only
    once the new one is complete)."""
    from safetensors.torch import save_file

    directory = Path(directory).expanduser()
    if directory.exists() and not directory.is_dir():
        raise ArtifactError(f"{directory} exists and is not a folder; an artifact is a folder")
    config = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "groundgrasp_version": __version__,
        "task": task,
        "model_class": model_class,
        "model_config": model_config,
        "backbone_identity": identity,
        "backbone_buffers": sorted(backbone_buffers),
        "dtype": dtype,
        "metrics": metrics or {},
        "decoding": _checked_decoding(decoding or {}, "decoding"),
        "source": source,
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "tensors": len(tensors),
        "parameters": int(trainable_parameters),
    }
    directory.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{directory.name}.tmp-", dir=directory.parent))
    try:
        save_file(tensors, str(stage / WEIGHTS_NAME), metadata={"format": FORMAT, "task": task})
        (stage / CONFIG_NAME).write_text(json.dumps(config, indent=2, default=str) + "\n")
        size = (stage / WEIGHTS_NAME).stat().st_size
        (stage / CARD_NAME).write_text(model_card(config, size, notes))
        _share_permissions(stage)
        old = None
        if directory.exists():
            old = directory.with_name(f".{directory.name}.old-{os.getpid()}")
            os.replace(directory, old)
        os.replace(stage, directory)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if stage.exists():
            shutil.rmtree(stage, ignore_errors=True)
    return directory


def current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _share_permissions(folder: Path) -> None:
    """Give a staged artifact the permissions of any file the user makes (0755 / 0644 under the
    usual umask 022), not mkdtemp's private 0700 (nor 0600 on the weights): it is made to share."""
    mask = current_umask()
    folder.chmod(0o777 & ~mask)
    for f in folder.iterdir():
        f.chmod(0o666 & ~mask)


def _format_metrics(metrics: dict[str, Any]) -> list[str]:
    """Model-card rows from either {split: {metric: value}} or a flat {name: value}."""
    if not metrics:
        return ["No evaluation was recorded with this artifact."]
    nested = {k: v for k, v in metrics.items() if isinstance(v, dict)}
    if nested:
        names = sorted({m for v in nested.values() for m in v})
        rows = ["| split | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
        for split, vals in nested.items():
            rows.append(f"| {split} | " + " | ".join(_fmt(vals.get(m)) for m in names) + " |")
        return rows
    return ["| metric | value |", "|---|---|"] + [f"| {k} | {_fmt(v)} |" for k, v in metrics.items()]


def _fmt(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else ("" if v is None else str(v))


def _decoding_lines(decoding: dict[str, Any]) -> list[str]:
    if "grasps_on_predicted_mask" not in decoding:
        return []
    how = "times the predicted mask's probability" if decoding["grasps_on_predicted_mask"] else "alone, as the release decodes"
    return [f"Evaluated with grasps ranked by quality {how}; `predict`, `serve` and `demo` rank them so too unless "
            "`grasps_on_predicted_mask=` says otherwise.", ""]


def model_card(config: dict[str, Any], weights_bytes: int, notes: str | None = None) -> str:
    ident = config["backbone_identity"]
    mc = config["model_config"]
    weights = ident.get("weights") or f"RANDOM (seed {ident.get('random_seed')})"
    lines = [
        "---", "library_name: groundgrasp", "tags: [groundgrasp, clip, peft, adapter, " + config["task"] + "]", "---", "",
        f"# groundgrasp {TASK_TITLES.get(config['task'], config['task'])} on {ident['arch']}", "",
        *(["**Full fine-tuning**: this artifact holds the whole fine-tuned CLIP as well as the decoder (its "
            "weights derive from the CLIP's, under that CLIP's license); it replaces the CLIP it is loaded onto.", ""]
          if mc.get("backbone", {}).get("finetune") else
          ["Adapter, decoder and depth-branch weights only; they load onto a frozen CLIP that the user "
           "supplies (see the groundgrasp README, section Model hub).", ""]),
        "```python",
        "import groundgrasp",
        f"model = groundgrasp.from_pretrained(\"<this folder or hub id>\")  # on CLIP weights {weights}",
        "result = model.predict(\"scene.png\", \"the red mug\")",
        "```", "",
        "## Backbone", "",
        f"- architecture: {ident['arch']}, image size {ident['image_size']}, context {ident['context_length']} tokens",
        f"- trained on CLIP weights: {weights}" + (f" (sha256 {ident['sha256']})" if ident.get("sha256") else ""),
        f"- backbone BatchNorm: {ident.get('batchnorm', 'frozen')}"
        + (f" ({len(config['backbone_buffers'])} CLIP tensors travel with the artifact)" if config["backbone_buffers"] else ""),
        f"- fusion: {mc.get('backbone', {}).get('fusion', 'vl_adapter')}"
        + ("" if mc.get("backbone", {}).get("forward_layers", True) else " without forward layers"),
        f"- depth fusion: {'yes' if mc.get('depth') else 'no'}", "",
        "## Size", "",
        f"- {config['parameters']:,} trainable parameters, {config['dtype']} tensors, "
        f"{weights_bytes / 2**20:.1f} MiB in {WEIGHTS_NAME}", "",
        "## Evaluation", "", *_format_metrics(config.get("metrics") or {}), "",
        *_decoding_lines(config.get("decoding") or {}),
        f"Source: {config.get('source') or 'saved from a groundgrasp model'}; groundgrasp {config['groundgrasp_version']}, "
        f"created {config['created']}.", "",
    ]
    if notes:
        lines += ["## Notes", "", notes, ""]
    return "\n".join(lines)


# -- loading ------------------------------------------------------------------------------------
def _looks_like_pickle(path: Path) -> bool:
    with open(path, "rb") as f:
        head = f.read(4)
    return head[:1] == b"\x80" or head == b"PK\x03\x04"  # a raw pickle or torch's zip format


def resolve_artifact(source: str | Path, revision: str | None = None) -> Path:
    """A local artifact folder, or a Hugging Face hub id downloaded (JSON, safetensors, card only)."""
    path = Path(source).expanduser()
    if path.is_dir():
        return path
    if path.is_file():
        kind = "a pickle (torch.save) file" if _looks_like_pickle(path) else "a file"
        raise ArtifactError(
            f"{path} is {kind}, not an artifact folder ({CONFIG_NAME} + {WEIGHTS_NAME}). Artifacts never "
            "unpickle. Convert a groundgrasp Lightning checkpoint with `python -m groundgrasp.hub export CKPT OUT`, "
            "an official ETOG / ETRG-RGS .pth with `python -m groundgrasp.hub convert-official PTH OUT --task res|rgs`."
        )
    text = str(source)
    if text.count("/") == 1 and not text.startswith((".", "/", "~")):
        from huggingface_hub import snapshot_download

        try:
            return Path(snapshot_download(text, revision=revision, allow_patterns=[CONFIG_NAME, WEIGHTS_NAME, CARD_NAME]))
        except Exception as e:
            raise ArtifactError(f"{text!r} is no local folder and could not be fetched from the Hugging Face hub: {e}") from e
    raise ArtifactError(f"artifact {text!r} does not exist (expected a folder with {CONFIG_NAME} and {WEIGHTS_NAME}, or a hub id user/name)")


def _checked_decoding(decoding: Any, where: str) -> dict[str, Any]:
    if not isinstance(decoding, dict):
        raise ArtifactError(f"{where}: 'decoding' must be an object of {DECODING_OPTIONS}, got {decoding!r}")
    for k, v in decoding.items():
        if k not in DECODING_OPTIONS or not isinstance(v, bool):
            raise ArtifactError(f"{where}: 'decoding' field {k!r}={v!r}; it records only {DECODING_OPTIONS}, each true or false")
    return dict(decoding)


def read_artifact_info(directory: str | Path) -> ArtifactInfo:
    directory = Path(directory)
    missing = [n for n in (CONFIG_NAME, WEIGHTS_NAME) if not (directory / n).is_file()]
    if missing:
        raise ArtifactError(f"{directory} is not a groundgrasp artifact: missing {', '.join(missing)}")
    cfg_path = directory / CONFIG_NAME
    try:
        raw = json.loads(cfg_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ArtifactError(f"{cfg_path} is not valid JSON: {e}") from e
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise ArtifactError(f"{cfg_path} is not a groundgrasp adapter config (its 'format' is {raw.get('format') if isinstance(raw, dict) else None!r}, expected {FORMAT!r})")
    version = raw.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise ArtifactError(
            f"{cfg_path} has format_version {version!r}; this groundgrasp ({__version__}) reads up to "
            f"{FORMAT_VERSION}. Upgrade groundgrasp to load it."
        )
    for field in ("task", "model_config", "backbone_identity"):
        if field not in raw:
            raise ArtifactError(f"{cfg_path} lacks the field {field!r}")
    from ..factory import MODELS

    if raw["task"] not in MODELS:
        raise ArtifactError(f"{cfg_path}: task {raw['task']!r} is not one this groundgrasp knows ({sorted(MODELS)})")
    return ArtifactInfo(directory, raw["task"], raw["model_config"], BackboneIdentity.from_dict(raw["backbone_identity"]),
                        tuple(raw.get("backbone_buffers", [])), raw.get("metrics") or {}, raw.get("dtype", "float32"), raw,
                        # artifacts from before 2026-12-24 record none: they decode as the release does
                        decoding=_checked_decoding(raw.get("decoding", {}), str(cfg_path)))


def _read_header(path: Path) -> dict[str, tuple[tuple[int, ...], str]]:
    """{name: (shape, dtype)} from a safetensors header, without reading the tensors."""
    from safetensors import safe_open

    if _looks_like_pickle(path):
        raise ArtifactError(f"{path} is a pickle (torch.save) file, not safetensors; artifacts never unpickle")
    try:
        with safe_open(str(path), framework="pt") as f:
            return {k: (tuple(f.get_slice(k).get_shape()), f.get_slice(k).get_dtype()) for k in f.keys()}
    except Exception as e:
        raise ArtifactError(f"{path} is not a readable safetensors file: {e}") from e


def check_tensors(info: ArtifactInfo, model: GroundingModel, header: dict[str, tuple[tuple[int, ...], str]]) -> None:
    """Every key of the model but the frozen backbone's must be in the file, nothing else may be,
    and every shape must match; the error lists all offenders."""
    weights = info.path / WEIGHTS_NAME
    state = model.state_dict()
    allowed_backbone = {BACKBONE_PREFIX + b for b in info.backbone_buffers}
    expected = {k for k in state if not k.startswith(BACKBONE_PREFIX) or k in allowed_backbone}
    missing = sorted(expected - header.keys())
    unexpected = sorted(header.keys() - state.keys()) + sorted(k for k in header.keys() & state.keys() - expected)
    wrong = [f"{k}: file {header[k][0]} vs model {tuple(state[k].shape)}" for k in sorted(header.keys() & expected)
             if tuple(state[k].shape) != header[k][0]]
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing tensors: {missing[:8]}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected tensors: {unexpected[:8]}")
    if wrong:
        problems.append(f"{len(wrong)} tensors of the wrong shape: {wrong[:8]}")
    if problems:
        raise ArtifactError(f"{weights} does not fit the model its config describes: " + "; ".join(problems))


def build_from_info(info: ArtifactInfo, weights: str | None, backbone: str | None = None) -> GroundingModel:
    """Build the model an artifact describes on the CLIP `weights` (no trainable weights loaded)."""
    from ..backbones.specs import get_backbone_spec
    from ..factory import model_from_config

    arch = info.identity.arch
    if weights == "auto":
        weights = info.identity.weights  # the CLIP it was trained on ("openai", a file, or its random seed)
    if backbone is not None and get_backbone_spec(backbone).name != arch:
        raise ArtifactError(f"{info.path} is an artifact for backbone {arch!r}, not {backbone!r}")
    cfg = json.loads(json.dumps(info.model_config))  # a deep copy
    cfg["backbone"] = {**cfg["backbone"], "weights": weights}
    if "depth_weights" in cfg:
        cfg["depth_weights"] = None  # the depth branch's weights come from the artifact
    return model_from_config({"task": info.task, **cfg})


def load_tensors_into(model: GroundingModel, info: ArtifactInfo) -> None:
    from safetensors.torch import load_file

    path = info.path / WEIGHTS_NAME
    tensors = load_file(str(path))
    result = model.load_state_dict(tensors, strict=False)
    leftover = [k for k in result.missing_keys if not k.startswith(BACKBONE_PREFIX)]
    if leftover or result.unexpected_keys:  # check_tensors ran first; this is a second guard
        raise ArtifactError(f"{path}: missing {leftover[:8]}, unexpected {result.unexpected_keys[:8]}")


def build_unloaded(source: str | Path, weights: str | None = "auto", backbone: str | None = None,
                   revision: str | None = None) -> tuple[GroundingModel, ArtifactInfo]:
    """The model an artifact describes, on its frozen CLIP, every tensor name and shape checked,
    its own tensors not loaded yet (`load_tensors_into`)."""
    directory = resolve_artifact(source, revision)
    info = read_artifact_info(directory)
    header = _read_header(directory / WEIGHTS_NAME)
    model = build_from_info(info, weights, backbone)
    check_tensors(info, model, header)
    try:
        check_identity(model.identity, info.identity.to_dict(), str(directory))
    except CheckpointError as e:
        raise ArtifactError(str(e)) from e
    return model, info


def from_pretrained(
    source: str | Path,
    weights: str | None = "auto",
    backbone: str | None = None,
    revision: str | None = None,
    device: str | torch.device = "cpu",
) -> GroundingModel:
    """Build the frozen CLIP (`weights`: "auto" = the weights the artifact records it was trained
    on, "openai", a CLIP weight file, or None for random init), then load the artifact's adapter,
    decoder and depth branch onto it. Returns the model in eval mode. `backbone` (optional)
    asserts the architecture the caller expects."""
    model, info = build_unloaded(source, weights, backbone, revision)
    load_tensors_into(model, info)
    model.artifact_info = info
    model.recorded_decoding = info.decoding
    return model.to(device).eval()


# -- conversion and publishing ----------------------------------------------------------------
def _run_metrics(ckpt_path: Path) -> dict[str, Any]:
    """The test metrics a training run recorded next to its checkpoints, if any."""
    found = ckpt_path.parent.parent / "test_metrics.json"
    if found.is_file():
        try:
            return json.loads(found.read_text()).get("splits", {})
        except (json.JSONDecodeError, AttributeError):
            return {}
    return {}


def export_checkpoint(
    ckpt_path: str | Path, directory: str | Path, dtype: str = "float32", metrics: dict[str, Any] | None = None
) -> Path:
    """A groundgrasp Lightning checkpoint -> an artifact folder. The model is rebuilt on a random
    CLIP only to check every tensor name and shape; the artifact records the checkpoint's own
    backbone identity. Metrics default to the run's `test_metrics.json` when there is one."""
    from .loading import model_from_lightning_checkpoint

    ckpt_path = Path(ckpt_path)
    # on a random CLIP: only the trainable tensors are wanted, checked against the config
    model, ckpt = model_from_lightning_checkpoint(ckpt_path, None, check_weights=False)
    meta = ckpt[META_KEY]
    epoch, step = ckpt.get("epoch"), ckpt.get("global_step")
    return write_artifact(
        directory, artifact_tensors(model, dtype), task=model.task, model_class=type(model).__name__,
        model_config=meta["model_config"], identity=meta["backbone_identity"],
        backbone_buffers=model.backbone.persistent_backbone_buffers(),
        trainable_parameters=model.parameter_summary()["trainable"],
        metrics=metrics if metrics is not None else _run_metrics(ckpt_path), dtype=dtype,
        source=f"Lightning checkpoint {ckpt_path.name} (epoch {epoch}, step {step})",
        decoding=model.recorded_decoding,
    )


def push_to_hub(
    source: GroundingModel | str | Path,
    repo_id: str,
    private: bool = False,
    token: str | None = None,
    commit_message: str = "Upload groundgrasp adapter",
    dtype: str = "float32",
    metrics: dict[str, Any] | None = None,
) -> str:
    """Upload an artifact (a folder, or a model saved on the fly) to the Hugging Face hub; returns the
    commit URL. Only the artifact's three files are uploaded."""
    from huggingface_hub import HfApi

    api = HfApi(token=token)
    with tempfile.TemporaryDirectory() as tmp:
        if isinstance(source, GroundingModel):
            folder = save_artifact(source, Path(tmp) / "artifact", metrics=metrics, dtype=dtype)
        else:
            folder = Path(source)
            read_artifact_info(folder)  # refuse to publish something that would not load
            _read_header(folder / WEIGHTS_NAME)
        api.create_repo(repo_id, private=private, exist_ok=True)
        info = api.upload_folder(repo_id=repo_id, folder_path=str(folder), commit_message=commit_message,
                                 allow_patterns=[CONFIG_NAME, WEIGHTS_NAME, CARD_NAME])
    return str(getattr(info, "commit_url", info))
