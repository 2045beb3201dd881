"""How fast could a forward be on this CPU? A lower bound from arithmetic alone: the multiply-adds
of one forward (torch.utils.flop_counter, by module) divided by the rate this machine sustains on
a large fp32 matrix product with the same threads. A latency target below the bound cannot be met
in fp32 here, whatever the runtime. With --train-batch, also one training step's (forward and
backward at that batch, the CLIP frozen as it trains: input gradients through it, weight
gradients for the adapter, depth branch and decoder only).

    python benchmarks/compute_bound.py --out benchmarks/results/compute_bound.json
    python benchmarks/compute_bound.py --train-batch 4 --out benchmarks/results/compute_bound_train.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import cpu_flags, cpu_model  # noqa: E402

TARGETS = {"etrg": ("rgs", 20, {"depth_weights": None}), "etog": ("res", 17, {})}


def gemm_rate(n: int, calls: int) -> float:
    """Sustained fp32 multiply-adds per second of an (n x n) @ (n x n) product (median of calls)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    for _ in range(3):
        a @ b
    times = []
    for _ in range(calls):
        t = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t)
    return n ** 3 / sorted(times)[len(times) // 2]


def model_and_inputs(target: str, backbone: str, size: int, batch: int):
    """A random-weight model of `target` (seed 0) and one batch of inputs for it."""
    from groundgrasp import create_model

    task, context, kwargs = TARGETS[target]
    torch.manual_seed(0)
    model = create_model(task, backbone, image_size=size, **kwargs)
    image, tokens = torch.randn(batch, 3, size, size), torch.zeros(batch, context, dtype=torch.long)
    tokens[:, :5] = torch.tensor([49406, 518, 736, 3814, 49407])
    depth = torch.rand(batch, 1, size, size) if task == "rgs" else None
    return model, (image, tokens, depth)


def forward_macs(target: str, backbone: str, size: int) -> dict[str, float]:
    """Multiply-adds of one batch-1 forward, in total and per top-level module."""
    from torch.utils.flop_counter import FlopCounterMode

    model, inputs = model_and_inputs(target, backbone, size, 1)
    with torch.no_grad(), FlopCounterMode(display=False, depth=2) as counter:
        model.eval()(*inputs)
    counts = counter.get_flop_counts()
    name = type(model).__name__
    per_module = {k.removeprefix(name + "."): sum(v.values()) / 2 for k, v in counts.items() if k.count(".") == 1}
    return {"total": counter.get_total_flops() / 2, **dict(sorted(per_module.items(), key=lambda kv: -kv[1]))}


def output_tensors(x) -> list[torch.Tensor]:
    if torch.is_tensor(x):
        return [x]
    if dataclasses.is_dataclass(x):  # the models' outputs
        x = [getattr(x, f.name) for f in dataclasses.fields(x)]
    elif isinstance(x, dict):
        x = list(x.values())
    return [t for v in x for t in output_tensors(v)] if isinstance(x, (list, tuple)) else []


def train_step_macs(target: str, backbone: str, size: int, batch: int) -> dict[str, float]:
    """Multiply-adds of one training step's forward and backward (no optimiser: its cost is
    per parameter, not per multiply-add), the model in train mode with its frozen CLIP."""
    from torch.utils.flop_counter import FlopCounterMode

    model, inputs = model_and_inputs(target, backbone, size, batch)
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    with FlopCounterMode(display=False) as counter:
        out = model.train()(*inputs)
        forward = counter.get_total_flops() / 2
        sum(t.float().mean() for t in output_tensors(out) if t.is_floating_point()).backward()
    total = counter.get_total_flops() / 2
    return {"total": total, "forward": forward, "backward": total - forward, "trainable_parameters": trainable}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--targets", default="etrg,etog")
    ap.add_argument("--backbone", default="r50")
    ap.add_argument("--size", type=int, default=416)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--gemm-size", type=int, default=2048)
    ap.add_argument("--calls", type=int, default=10)
    ap.add_argument("--train-batch", type=int, default=0, help="also count one training step at this batch (0: no)")
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    warnings.filterwarnings("ignore")
    torch.set_num_threads(a.threads)
    rate = gemm_rate(a.gemm_size, a.calls)
    report = {"machine": {"cpu": cpu_model(), "cpu_flags": cpu_flags(), "threads": a.threads, "torch": torch.__version__},
              "command": "python benchmarks/compute_bound.py " + " ".join(sys.argv[1:]),
              "gemm": {"size": a.gemm_size, "fp32_gmac_per_s": rate / 1e9}, "targets": {}}
    for target in a.targets.split(","):
        macs = forward_macs(target, a.backbone, a.size)
        report["targets"][target] = {"backbone": a.backbone, "size": a.size,
                                     "gmac": {k: round(v / 1e9, 2) for k, v in macs.items()},
                                     "fp32_bound_ms": 1e3 * macs["total"] / rate}
        if a.train_batch:
            step = train_step_macs(target, a.backbone, a.size, a.train_batch)
            report["targets"][target]["train_step"] = {
                "batch": a.train_batch, "trainable_parameters": step["trainable_parameters"],
                "gmac": {k: round(step[k] / 1e9, 2) for k in ("total", "forward", "backward")},
                "fp32_bound_s": step["total"] / rate}
        print(target, json.dumps(report["targets"][target]), flush=True)
    print(f"fp32 GEMM: {rate / 1e9:.1f} GMAC/s")
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(report, indent=2))
        print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
