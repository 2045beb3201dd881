"""The projector's two forms in the PyTorch predictor: grouped convolution (the default) against
the matrix product and shifted sum of taps (`DynamicKernelProjector.tap_matmul`, what
fast_training and the ONNX export use), fp32, RN50 416 px, batch 1, random weights. Interleaved
calls (A B B A ...) so drift hits both; p50 of each.

    python benchmarks/bench_tap_matmul.py --targets etrg,etog --out benchmarks/results/tap_matmul_torch_avx2.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_predict import CONTEXT, MODEL_KWARGS, TASK, _inputs  # noqa: E402
from compute_bound import output_tensors  # noqa: E402
from machine import cpu_flags, cpu_model  # noqa: E402


def measure(target: str, calls: int) -> dict:
    from groundgrasp import create_model
    from groundgrasp.inference import Predictor
    from groundgrasp.modules.decoder import DynamicKernelProjector

    torch.manual_seed(0)
    model = create_model(TASK[target], "r50", image_size=416, **MODEL_KWARGS[target])
    predictor = Predictor(model, precision="fp32", frame_cache=0)
    projectors = [m for m in model.modules() if isinstance(m, DynamicKernelProjector)]
    rgb, depth, sentences = _inputs(416, 1, CONTEXT[target])
    batch, *_ = predictor.prepare(rgb, sentences[0], depth if TASK[target] == "rgs" else None)

    def use_taps(on: bool) -> None:
        for p in projectors:
            p.tap_matmul = on

    outs = {}
    for on in (False, True):
        use_taps(on)
        outs[on] = output_tensors(predictor.run(batch))
    diff = max(float((a.float() - b.float()).abs().max()) for a, b in zip(outs[False], outs[True]))
    times = {False: [], True: []}
    for on in (False, True, False, True):  # warm-up
        use_taps(on)
        predictor.run(batch)
    for i in range(calls):
        for on in (False, True) if i % 2 == 0 else (True, False):
            use_taps(on)
            t = time.perf_counter()
            predictor.run(batch)
            times[on].append((time.perf_counter() - t) * 1000)
    return {"grouped_conv_p50_ms": float(np.median(times[False])), "tap_matmul_p50_ms": float(np.median(times[True])),
            "max_abs_output_diff": diff, "grouped_ms": times[False], "tap_ms": times[True]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--targets", default="etrg,etog")
    ap.add_argument("--calls", type=int, default=12)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    report = {"machine": {"cpu": cpu_model(), "cpu_flags": cpu_flags(), "threads": a.threads, "torch": torch.__version__},
              "command": "python benchmarks/bench_tap_matmul.py " + " ".join(sys.argv[1:]), "targets": {}}
    for target in a.targets.split(","):
        report["targets"][target] = r = measure(target, a.calls)
        print(target, {k: v for k, v in r.items() if not k.endswith("_ms") or "p50" in k}, flush=True)
    if a.out:
        a.out.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
