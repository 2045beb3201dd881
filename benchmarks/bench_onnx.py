"""ONNX Runtime against PyTorch: forward latency of ETOG and ETRG-A with depth (RN50, 416 px,
batch 1, one sentence, random weights), p50 over `--calls`, the exported graph against the
PyTorch model in fp32 and in bf16 + channels-last, and the export's agreement and file size.

    python benchmarks/bench_onnx.py --out benchmarks/results/onnx_latency.json
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import cpu_flags  # noqa: E402


def p50(f, calls: int) -> float:
    f()
    out = []
    for _ in range(calls):
        s = time.perf_counter()
        f()
        out.append(time.perf_counter() - s)
    return 1000 * statistics.median(out)


def example(target: str, backbone: str, size: int):
    """(model, image, tokens, depth or None): `target` ("etog", "etrg": with depth) on random
    weights, seeded, and one frame with one sentence."""
    from groundgrasp import create_model

    task = {"etog": "res", "etrg": "rgs"}[target]
    extra = {"depth": True, "depth_weights": None} if task == "rgs" else {}
    torch.manual_seed(0)
    model = create_model(task, backbone, image_size=size, **extra).eval()
    image, depth = torch.randn(1, 3, size, size), torch.rand(1, 1, size, size)
    tokens = torch.zeros(1, model.backbone.context_length, dtype=torch.long)
    tokens[0, :5] = torch.tensor([49406, 518, 736, 3814, 49407])
    return model, image, tokens, depth if task == "rgs" else None


def random_feeds(size: int, tokens: torch.Tensor, with_depth: bool, n: int = 4, seed: int = 1) -> list[dict]:
    """`n` seeded random ONNX feeds (one image, one sentence): calibration frames for timing an
    int8 graph, whose cost does not depend on its ranges."""
    g = torch.Generator().manual_seed(seed)
    feeds = []
    for _ in range(n):
        feed = {"image": torch.randn(1, 3, size, size, generator=g).numpy(), "tokens": tokens.numpy()}
        if with_depth:
            feed["depth"] = torch.rand(1, 1, size, size, generator=g).numpy()
        feeds.append(feed)
    return feeds


def measure(target: str, a) -> dict:
    from groundgrasp.onnx_export import export_onnx, load_onnx

    model, image, tokens, d = example(target, a.backbone, a.size)
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        path = export_onnx(model, Path(tmp) / "model.onnx")
        export_s = time.perf_counter() - t
        size_mib = path.stat().st_size / 2**20
        onnx_model = load_onnx(path, threads=a.threads)
        with torch.inference_mode():
            ref = model(image, tokens, d)
            got = onnx_model(image, tokens, d)
            row = {"target": target, "backbone": a.backbone, "size": a.size, "export_s": export_s, "onnx_mib": size_mib,
                   "max_abs_diff_logits": float((got.logits - ref.logits).abs().max()),
                   "onnxruntime_fp32_ms": p50(lambda: onnx_model(image, tokens, d), a.calls),
                   "torch_fp32_ms": p50(lambda: model(image, tokens, d), a.calls)}
            cl = model.to(memory_format=torch.channels_last)
            x = image.contiguous(memory_format=torch.channels_last)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                row["torch_bf16_cl_ms"] = p50(lambda: cl(x, tokens, d), a.calls)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--targets", default="etog,etrg")
    ap.add_argument("--backbone", default="r50")
    ap.add_argument("--size", type=int, default=416)
    ap.add_argument("--calls", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    warnings.filterwarnings("ignore")
    torch.set_num_threads(a.threads)
    rows = []
    for target in a.targets.split(","):
        row = measure(target, a)
        rows.append(row)
        print(json.dumps(row), flush=True)
    result = {"rows": rows, "threads": a.threads, "torch": torch.__version__, "python": platform.python_version(),
              "cpu_flags": cpu_flags()}
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
