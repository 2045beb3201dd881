"""`train(cfg)` and `evaluate(cfg)`: plain functions over a composed Hydra config.

`src/train.py` and `src/eval.py` are thin `@hydra.main` wrappers around these, so tests and
sweeps call them directly.
"""

from __future__ import annotations

import json
import logging
import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

import hydra
import lightning as L
import torch
from omegaconf import DictConfig, OmegaConf, open_dict

from ..checkpoint import CheckpointError, atomic_checkpoint_io, validate_checkpoint_file
from .checkpointing import ValidateLastStep
from .module import GroundingTask

log = logging.getLogger(__name__)

BACKBONE_ARGS = (
    "name", "weights", "image_size", "context_length", "adapter_dim", "adapter_heads", "adapter_ffn_dim",
    "adapter_dropout", "text_fusion_layers", "visual_fusion_layers", "train_position_embeddings", "batchnorm",
    "random_seed", "vit_release_layout", "fp16_rounding", "fusion", "forward_layers", "finetune",
)


def model_config(cfg: DictConfig) -> dict[str, Any]:
    """The plain model config (task, backbone args, model args) that rebuilds the model."""
    bb = OmegaConf.to_container(cfg.backbone, resolve=True)
    backbone = {k: bb[k] for k in BACKBONE_ARGS if k in bb}
    for k in ("text_fusion_layers", "visual_fusion_layers"):
        if backbone.get(k) is not None:
            backbone[k] = list(backbone[k])
    return {"task": cfg.task.name, "backbone": backbone, **OmegaConf.to_container(cfg.task.model, resolve=True)}


def _check_task(cfg: DictConfig) -> None:
    if not cfg.task.get("implemented", True):
        raise NotImplementedError(
            f"task={cfg.task.name} composes but is not implemented yet (its model and data arrive with their own issue); "
            "task=res is available"
        )


def _setup_threads(cfg: DictConfig) -> None:
    if cfg.get("threads"):
        torch.set_num_threads(int(cfg.threads))
    torch.set_flush_denormal(True)  # cheap insurance against denormal slow-downs on CPU


def cpu_has_bf16() -> bool | None:
    """Whether this CPU computes bfloat16 natively (AVX-512 BF16 or AMX); None where unknown."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return None
    flags = next((line.split(":", 1)[1].split() for line in text.splitlines() if line.startswith("flags")), None)
    return None if flags is None else bool({"avx512_bf16", "amx_bf16"} & set(flags))


def warn_if_bf16_is_emulated(cfg: DictConfig) -> None:
    """bf16 autocast on a CPU without bf16 arithmetic is emulated: measured 2.1x slower than
    fp32 per ETOG quickstart step on a 2-core Xeon without AVX-512 BF16 / AMX (and 2-3x faster
    than fp32 on one with AMX). Say so instead of silently running slow; the numbers of a seed
    stay those of the configured precision."""
    trainer = cfg.get("trainer") or {}
    if not str(trainer.get("precision", "")).startswith("bf16") or trainer.get("accelerator", "cpu") != "cpu":
        return
    if cpu_has_bf16() is False:
        log.warning("trainer.precision=%s on a CPU without bfloat16 arithmetic (no avx512_bf16 / amx_bf16 flag): "
                    "bf16 is emulated here and about 2x slower than trainer.precision=32-true, which gives "
                    "slightly different numbers", trainer.get("precision"))


def resolve_auto_precision(cfg: DictConfig) -> None:
    """`trainer.precision=auto` (the quickstarts; ETRG-B's online rounds: `task.online.bf16=auto`):
    bf16-mixed on a GPU or on a CPU with bfloat16 arithmetic, 32-true on any other CPU, where bf16
    is emulated and about 2x slower. The choice is written into `cfg` (and so into the run's
    config.yaml) and printed: the numbers of a seed are those of the precision that ran."""
    trainer = cfg.get("trainer") or {}
    online = (cfg.get("task") or {}).get("online") or {}
    if str(trainer.get("precision", "")) != "auto" and str(online.get("bf16", "")) != "auto":
        return
    accelerator = str(trainer.get("accelerator", "cpu"))
    on_cpu = accelerator == "cpu" or (accelerator == "auto" and not torch.cuda.is_available())
    bf16 = not on_cpu or bool(cpu_has_bf16())
    why = "a GPU" if not on_cpu else ("a CPU with bfloat16 arithmetic" if bf16
                                      else "a CPU without bfloat16 arithmetic (no avx512_bf16 / amx_bf16 flag)")
    with open_dict(cfg):
        if str(trainer.get("precision", "")) == "auto":
            cfg.trainer.precision = "bf16-mixed" if bf16 else "32-true"
            print(f"trainer.precision=auto: {cfg.trainer.precision} on {why}", flush=True)
        if str(online.get("bf16", "")) == "auto":  # the online rounds run on the CPU, whatever trains after them
            cfg.task.online.bf16 = bool(cpu_has_bf16())
            print(f"task.online.bf16=auto: {cfg.task.online.bf16} (CPU bfloat16 arithmetic: {cpu_has_bf16()})", flush=True)


def _prepare_run(cfg: DictConfig) -> Path:
    """What every run does first: refuse unimplemented tasks, set threads and seeds, make the run folder."""
    _check_task(cfg)
    resolve_auto_precision(cfg)
    warn_if_bf16_is_emulated(cfg)
    _setup_threads(cfg)
    L.seed_everything(cfg.seed, workers=True)
    out = Path(cfg.paths.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    return out


def write_run_record(out: Path, cfg: DictConfig, module: GroundingTask) -> None:
    """Keep what reproduces the run: composed config, git commit, package versions, backbone."""
    OmegaConf.save(cfg, out / "config.yaml", resolve=True)
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                                cwd=Path(__file__).parent).stdout.strip() or None
    except Exception:
        commit = None
    pkgs = {}
    for name in ("torch", "lightning", "open_clip_torch", "torchmetrics", "hydra-core", "groundgrasp", "pybullet"):
        try:
            pkgs[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    record = {"git_commit": commit, "python": platform.python_version(), "packages": pkgs,
              "backbone_identity": module.model.identity.to_dict(), "parameters": module.model.parameter_summary()}
    (out / "run_record.json").write_text(json.dumps(record, indent=2))


def _loggers(cfg: DictConfig):
    return [hydra.utils.instantiate(c) for c in (cfg.get("logger") or {}).values() if c is not None]


def _callbacks(cfg: DictConfig):
    return [hydra.utils.instantiate(c) for c in (cfg.get("callbacks") or {}).values() if c is not None]


def build_module(cfg: DictConfig) -> GroundingTask:
    return GroundingTask(
        model=model_config(cfg),
        optimizer={**OmegaConf.to_container(cfg.task.optimizer, resolve=True),
                   **({"clip_lr_scale": float(cfg.backbone.get("clip_lr_scale", 0.1))} if cfg.backbone.get("finetune") else {})},
        scheduler=OmegaConf.to_container(cfg.task.scheduler, resolve=True),
        metrics=OmegaConf.to_container(cfg.task.metrics, resolve=True),
        channels_last=bool(cfg.get("channels_last", False)),
        fast_training=bool(cfg.get("fast_training", False)),
        frame_cache_mb=float(cfg.get("frame_cache_mb", 0) or 0),
    )


def build_datamodule(cfg: DictConfig):
    data = cfg.data
    smoke = cfg.get("smoke_data")
    if smoke is not None:  # debug=smoke: the generated dataset of the task's format, same loaders
        if cfg.task.name not in smoke:
            raise ValueError(f"debug=smoke has no generated dataset for task={cfg.task.name}")
        log.warning("debug=smoke: using the generated %s dataset instead of data=%s", cfg.task.name, cfg.data.get("_target_"))
        data = smoke[cfg.task.name]
    return hydra.utils.instantiate(data, image_size=cfg.backbone.image_size, context_length=cfg.backbone.context_length,
                                   seed=int(cfg.get("seed", 0)))


def resolve_ckpt_path(ckpt: str | None, out: Path) -> str | None:
    if ckpt in (None, ""):
        return None
    if ckpt == "last":
        path = out / "checkpoints" / "last.ckpt"
        if not path.is_file():
            raise CheckpointError(f"ckpt_path=last but {path} does not exist; pass the run folder's checkpoint path")
        return str(path)
    return str(ckpt)


def is_rank_zero() -> bool:
    """The process that writes run files (rank 0 of a DDP job; from the launcher's environment)."""
    from lightning.pytorch.utilities import rank_zero_only

    return getattr(rank_zero_only, "rank", 0) == 0


def _metrics_to_floats(d: dict[str, Any]) -> dict[str, float]:
    return {k: float(v) for k, v in d.items()}


def train(cfg: DictConfig) -> tuple[dict[str, float], dict[str, Any]]:
    """Train (and by default test) the model `cfg` describes. Returns (metrics, objects)."""
    if cfg.task.name == "rga":  # online collection in the simulator, replay, simulator evaluation
        from .affordance import train_affordance

        return train_affordance(cfg)
    out = _prepare_run(cfg)
    datamodule = build_datamodule(cfg)
    module = build_module(cfg)
    if cfg.get("print_summary", True):
        print(module.model.format_parameter_summary(), flush=True)
    ckpt_path = resolve_ckpt_path(cfg.get("ckpt_path"), out)
    if ckpt_path:
        validate_checkpoint_file(ckpt_path, module.model.identity)  # before any training starts
    if is_rank_zero():
        write_run_record(out, cfg, module)
    loggers = _loggers(cfg)
    callbacks = [c for c in _callbacks(cfg) if loggers or not isinstance(c, L.pytorch.callbacks.LearningRateMonitor)]
    callbacks.append(ValidateLastStep())  # the final weights are validated, so they can be the best
    trainer: L.Trainer = hydra.utils.instantiate(cfg.trainer, callbacks=callbacks, logger=loggers or False,
                                                 default_root_dir=str(out), plugins=[atomic_checkpoint_io()])
    trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt_path)
    metrics = _metrics_to_floats(trainer.callback_metrics)
    if cfg.get("test_after_training", True):
        best = trainer.checkpoint_callback.best_model_path if trainer.checkpoint_callback else ""
        results = run_test(trainer, module, datamodule, best or None, out)
        metrics.update({f"test/{split}/{k}": v for split, r in results.items() for k, v in r.items()})
    if trainer.is_global_zero:
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics, {"trainer": trainer, "module": module, "datamodule": datamodule, "output_dir": out}


def run_test(trainer: L.Trainer, module: GroundingTask, datamodule, ckpt_path: str | None, out: Path) -> dict[str, dict[str, float]]:
    """Evaluate every test split; print one table and save it as JSON."""
    from ..reporting import format_res_table

    datamodule.setup("test")
    splits = list(datamodule.test_sets)
    trainer.test(module, datamodule=datamodule, ckpt_path=ckpt_path, verbose=False)
    results = {split: module.test_results[i] for i, split in enumerate(splits)}  # synchronised over ranks
    if trainer.is_global_zero:
        print(format_res_table(results), flush=True)
        (out / "test_metrics.json").write_text(json.dumps({"checkpoint": ckpt_path, "splits": results}, indent=2))
    return results


def evaluate(cfg: DictConfig) -> tuple[dict[str, Any], dict[str, Any]]:
    """Evaluate `cfg.ckpt_path` on every test split of `cfg.data` (task=rga: in the simulator)."""
    if cfg.task.name == "rga":
        from .affordance import evaluate_affordance

        return evaluate_affordance(cfg)
    out = _prepare_run(cfg)
    module = build_module(cfg)
    ckpt = validate_checkpoint_file(cfg.ckpt_path, module.model.identity)
    # The model must be rebuilt as it was trained (decoder sizes and all), not as this config says.
    trained = ckpt["groundgrasp"]["model_config"]
    if trained != module.model.config:
        module = GroundingTask(model={**trained, "backbone": {**trained["backbone"], "weights": module.model.config["backbone"]["weights"]}},
                               metrics=OmegaConf.to_container(cfg.task.metrics, resolve=True),
                               channels_last=module.channels_last)
    datamodule = build_datamodule(cfg)
    if cfg.get("splits"):
        datamodule.test_splits = list(cfg.splits)
    trainer: L.Trainer = hydra.utils.instantiate(cfg.trainer, logger=False, default_root_dir=str(out), callbacks=[])
    if cfg.get("sim"):
        check_sim_options(cfg, datamodule.test_splits)  # before the evaluation, not after it
    results = run_test(trainer, module, datamodule, str(cfg.ckpt_path), out)
    if cfg.get("sim"):
        results["executed"] = execute_in_simulator(cfg, module, datamodule, out)
    return results, {"trainer": trainer, "module": module, "output_dir": out}


def check_sim_options(cfg: DictConfig, splits: list[str]) -> None:
    if cfg.task.name != "rgs":
        raise ValueError(f"sim=true executes ETRG-A grasps (task=rgs); task={cfg.task.name} has none "
                         "(task=rga is always evaluated in the simulator)")
    if cfg.get("sim_split", "test") not in splits:
        raise ValueError(f"sim_split={cfg.get('sim_split')!r} is not among the evaluated splits {splits} (set splits=)")
    n = cfg.get("sim_samples")
    if n is not None and (not isinstance(n, int) or n < 1):
        raise ValueError(f"sim_samples must be a positive integer or null (all), got {n!r}")


def execute_in_simulator(cfg: DictConfig, module: GroundingTask, datamodule, out: Path) -> dict[str, Any]:
    """`sim=true`: ETRG-A's top-1 grasps, the ground-truth rectangles and a random-object
    baseline tried by the simulator's gripper on the synthetic OCID-VLG test scenes."""
    from ..sim.ocid_execution import evaluate_executed

    split = cfg.get("sim_split", "test")
    report = evaluate_executed(module, datamodule.test_sets[split], max_samples=cfg.get("sim_samples"), seed=int(cfg.seed))
    print(report.format(), flush=True)
    result = {"split": split, **report.to_dict()}
    (out / "executed_grasps.json").write_text(json.dumps(result, indent=2))
    return result

