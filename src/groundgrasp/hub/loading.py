"""`load_model`: one entry point for artifacts (folders or hub ids) and Lightning checkpoints."""

from __future__ import annotations

from pathlib import Path

import torch

from ..checkpoint import CHECKPOINT_BACKBONE_PREFIX, META_KEY, check_identity, read_checkpoint
from ..models.base import GroundingModel
from .artifact import ArtifactError, decoding_record, from_pretrained


def load_model(source: str | Path, weights: str | None = "auto", device: str | torch.device = "cpu") -> GroundingModel:
    """An artifact folder / hub id (safetensors, never unpickled) or a groundgrasp Lightning
    `.ckpt` (a pickle: load only checkpoints you trust; export them to artifacts to share)."""
    path = Path(source).expanduser()
    if path.suffix in (".onnx", ".pt2"):  # an exported model: ONNX Runtime, or an AOTInductor package
        from ..onnx_export import load_exported

        return load_exported(path)
    if path.is_file() and path.suffix == ".ckpt":
        return model_from_lightning_checkpoint(path, weights)[0].to(device).eval()
    return from_pretrained(source, weights=weights, device=device)


def model_from_lightning_checkpoint(path: Path, weights: str | None, check_weights: bool = True) -> tuple[GroundingModel, dict]:
    """(model, checkpoint): the model a groundgrasp Lightning checkpoint records, on the CLIP
    `weights` ("auto": the recorded ones), its trainable state loaded and every key checked."""
    from ..factory import model_from_config

    ckpt = read_checkpoint(path)
    meta = ckpt[META_KEY]
    if "model_config" not in meta:
        raise ArtifactError(f"{path} records no model config; it predates artifacts and cannot be converted")
    foreign = [k for k in ckpt["state_dict"] if not k.startswith("model.")]
    if foreign:
        raise ArtifactError(f"{path}: state_dict keys outside the model: {foreign[:8]}")
    cfg = dict(meta["model_config"])
    if weights == "auto":
        weights = meta["backbone_identity"].get("weights")
    cfg["backbone"] = {**cfg["backbone"], "weights": weights}
    if "depth_weights" in cfg:
        cfg["depth_weights"] = None  # trained weights follow
    model = model_from_config(cfg)
    if check_weights:
        check_identity(model.identity, meta["backbone_identity"], str(path))
    state = {k.removeprefix("model."): v for k, v in ckpt["state_dict"].items()}
    result = model.load_state_dict(state, strict=False)
    missing = [k for k in result.missing_keys if not k.startswith(CHECKPOINT_BACKBONE_PREFIX.removeprefix("model."))]
    if missing or result.unexpected_keys:
        raise ArtifactError(f"{path}: missing {missing[:8]}, unexpected {result.unexpected_keys[:8]}")
    # the decoding its run evaluated with (task.metrics, saved by Lightning as a hyperparameter)
    model.recorded_decoding = decoding_record(model.task, (ckpt.get("hyper_parameters") or {}).get("metrics"))
    return model, ckpt
