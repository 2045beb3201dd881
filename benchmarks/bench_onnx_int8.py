"""int8 ONNX (`python -m groundgrasp.hub quantize-onnx`) against fp32: agreement on a trained model
and speed on RN50.

Agreement: a trained ETRG-A / ETOG checkpoint (e.g. the `quickstart_rgs` one on the mini CLIP)
exported to ONNX, quantised with activation ranges calibrated on `--calibration-frames` frames
of the *validation* split, then scored on the test split(s) next to PyTorch fp32 and the fp32
graph with the project's own metrics (mIoU, J@1, J@Any), and per sample the IoU of the int8
mask against the fp32 mask (the issue's >= 0.95) and the largest probability difference.

Speed: ETRG-A with depth and ETOG, RN50 at 416 px, random weights, batch 1, one sentence,
`--threads` threads: p50 over `--calls` of PyTorch fp32, ONNX Runtime fp32 and int8, and (where
OpenVINO is installed) OpenVINO fp32 and int8, plus bf16 and int8 + bf16 where the CPU has bf16
kernels. The agreement part scores the same OpenVINO rows.

    python benchmarks/bench_onnx_int8.py --ckpt <run>/checkpoints/best-*.ckpt \
        --overrides experiment=quickstart_rgs --out benchmarks/results/onnx_int8.json
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_onnx import example, p50, random_feeds  # noqa: E402
from machine import cpu_flags, cpu_model  # noqa: E402

from groundgrasp.onnx_export import CALIBRATION_METHODS, SCOPE_CHOICES  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


class _Exported(nn.Module):
    """An exported model where GroundingTask expects its nn.Module (metrics only; no loss)."""

    def __init__(self, exported, task: str):
        super().__init__()
        self.exported, self.task = exported, task

    def forward(self, image, tokens, depth=None):
        return self.exported(image, tokens, depth)

    def loss(self, out, batch):
        return torch.zeros(())


def feeds_of(batch: dict, use_depth: bool) -> list[dict[str, np.ndarray]]:
    """One ONNX feed per sample of a data batch (the graph takes one image and one sentence)."""
    out = []
    for i in range(batch["image"].shape[0]):
        feed = {"image": batch["image"][i:i + 1].float().contiguous().numpy(), "tokens": batch["tokens"][i:i + 1].long().numpy()}
        if use_depth:
            feed["depth"] = batch["depth"][i:i + 1].float().contiguous().numpy()
        out.append(feed)
    return out


def agreement(a) -> dict:
    from hydra import compose, initialize_config_dir

    from groundgrasp.hub.loading import model_from_lightning_checkpoint
    from groundgrasp.onnx_export import export_onnx, load_onnx, load_openvino, quantize_onnx
    from groundgrasp.training.module import GroundingTask
    from groundgrasp.training.run import build_datamodule

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="eval", overrides=a.overrides.split())
    model, ckpt = model_from_lightning_checkpoint(a.ckpt, "auto")
    model = model.float().eval()
    metrics_cfg = ckpt["hyper_parameters"].get("metrics") or {}
    use_depth = bool(getattr(model, "use_depth", False))
    dm = build_datamodule(cfg)
    dm.setup("fit")
    dm.setup("test")
    row: dict = {"ckpt": str(a.ckpt), "overrides": a.overrides, "calibration_frames": a.calibration_frames,
                 "scope": a.scope, "calibration_method": a.calibration_method,
                 "calibration_split": dm.val_split}
    with tempfile.TemporaryDirectory() as tmp:
        fp32_path = export_onnx(model, Path(tmp) / "model.onnx")
        feeds: list[dict[str, np.ndarray]] = []
        for batch in dm.val_dataloader():
            feeds += feeds_of(batch, use_depth)
            if len(feeds) >= a.calibration_frames:
                break
        t = time.perf_counter()
        int8_path = quantize_onnx(fp32_path, Path(tmp) / "model.int8.onnx", feeds[: a.calibration_frames],
                                  scopes=SCOPE_CHOICES[a.scope], calibration=a.calibration_method)
        row["quantize_s"] = time.perf_counter() - t
        row["onnx_mib"] = {"fp32": fp32_path.stat().st_size / 2**20, "int8": int8_path.stat().st_size / 2**20}
        runs = {"torch_fp32": model, "onnx_fp32": _Exported(load_onnx(fp32_path, a.threads), model.task),
                "onnx_int8": _Exported(load_onnx(int8_path, a.threads), model.task)}
        for name, path, precision in openvino_runs(fp32_path, int8_path):
            runs[name] = _Exported(load_openvino(path, a.threads, precision), model.task)
        modules = {}
        for name, m in runs.items():  # the same metrics code as src/eval.py, around each model
            modules[name] = GroundingTask(model=model.config, metrics=metrics_cfg)
            modules[name].model = m
        results: dict = {}
        for split, loader in zip(dm.test_sets, dm.test_dataloader()):
            metrics = {name: mod._make_metrics(mod.metrics_cfg) for name, mod in modules.items()}
            others = [name for name in modules if name != "torch_fp32"]
            ious: dict[str, list[float]] = {name: [] for name in others}
            diffs: dict[str, list[float]] = {name: [] for name in others}
            thr = metrics_cfg.get("threshold", 0.35)
            for batch in loader:
                with torch.inference_mode():
                    outs = {name: mod._eval_step(batch, metrics[name], "test") for name, mod in modules.items()}
                ref = torch.sigmoid(outs["torch_fp32"].logits.float())
                for name in others:
                    q = torch.sigmoid(outs[name].logits.float())
                    diffs[name].append(float((ref - q).abs().max()))
                    for r, p in zip(ref > thr, q > thr):  # each runtime's mask against PyTorch fp32's, in the model's frame
                        union = (r | p).sum().item()
                        ious[name].append(1.0 if union == 0 else (r & p).sum().item() / union)
            results[split] = {name: {k: float(v) for k, v in mod._compute(metrics[name]).items()} for name, mod in modules.items()}
            results[split]["vs_torch_fp32"] = {
                name: {"mask_iou_mean": float(np.mean(ious[name])), "mask_iou_min": float(np.min(ious[name])),
                       "max_prob_diff": float(max(diffs[name])), "samples": len(ious[name])} for name in others}
            results[split]["int8_vs_fp32"] = results[split]["vs_torch_fp32"]["onnx_int8"]  # the key older results use
            print(split, json.dumps(results[split]), flush=True)
        row["splits"] = results
    return row


def openvino_runs(fp32_path: Path, int8_path: Path) -> list[tuple[str, Path, str]]:
    """(name, file, precision) of the OpenVINO rows: fp32, int8, and bf16 ones where OpenVINO has
    bf16 kernels on this CPU; none where OpenVINO is not installed."""
    try:
        from groundgrasp.onnx_export import openvino_has_bf16
        bf16 = openvino_has_bf16()
    except ImportError:
        return []
    runs = [("openvino_fp32", fp32_path, "fp32"), ("openvino_int8", int8_path, "fp32")]
    if bf16:
        runs += [("openvino_bf16", fp32_path, "bf16"), ("openvino_int8_bf16", int8_path, "bf16")]
    return runs


def speed(target: str, a) -> dict:
    from groundgrasp.onnx_export import export_onnx, load_onnx, load_openvino, quantize_onnx

    model, image, tokens, d = example(target, a.backbone, a.size)
    row: dict = {"target": target, "backbone": a.backbone, "size": a.size}
    with tempfile.TemporaryDirectory() as tmp:
        fp32_path = export_onnx(model, Path(tmp) / "model.onnx")
        feeds = random_feeds(a.size, tokens, d is not None)
        t = time.perf_counter()
        int8_path = quantize_onnx(fp32_path, Path(tmp) / "model.int8.onnx", feeds)
        row["quantize_s"] = time.perf_counter() - t
        fp32, int8 = load_onnx(fp32_path, a.threads), load_onnx(int8_path, a.threads)
        with torch.inference_mode():
            row["torch_fp32_ms"] = p50(lambda: model(image, tokens, d), a.calls)
            row["onnxruntime_fp32_ms"] = p50(lambda: fp32(image, tokens, d), a.calls)
            row["onnxruntime_int8_ms"] = p50(lambda: int8(image, tokens, d), a.calls)
            for name, path, precision in openvino_runs(fp32_path, int8_path):
                ov_model = load_openvino(path, a.threads, precision)
                row[f"{name}_ms"] = p50(lambda m=ov_model: m(image, tokens, d), a.calls)
                del ov_model
    print(json.dumps(row), flush=True)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", type=Path, help="a trained checkpoint for the agreement part (skipped without)")
    ap.add_argument("--overrides", default="experiment=quickstart_rgs", help="the Hydra overrides its data needs")
    ap.add_argument("--calibration-frames", type=int, default=32)
    ap.add_argument("--scope", choices=sorted(SCOPE_CHOICES), default="encoders",
                    help="which modules' Conv / MatMul / Gemm go int8 (quantize_onnx's scopes)")
    ap.add_argument("--calibration-method", choices=CALIBRATION_METHODS, default="minmax")
    ap.add_argument("--speed-targets", default="etrg,etog", help="'' to skip the speed part")
    ap.add_argument("--backbone", default="r50")
    ap.add_argument("--size", type=int, default=416)
    ap.add_argument("--calls", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    warnings.filterwarnings("ignore")
    torch.set_num_threads(a.threads)
    result: dict = {"threads": a.threads, "torch": torch.__version__, "python": platform.python_version(),
                    "cpu_model": cpu_model(), "cpu_flags": cpu_flags()}
    import onnxruntime

    result["onnxruntime"] = onnxruntime.__version__
    if a.ckpt:
        result["agreement"] = agreement(a)
    result["speed"] = [speed(t, a) for t in a.speed_targets.split(",") if t]
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
