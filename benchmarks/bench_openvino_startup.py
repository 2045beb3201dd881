"""Start-up of a restarted process on the OpenVINO backend: how long a new process takes from
loading an exported ETRG-A (RN50 + depth, 416 px, random weights) to its first answer, with
OpenVINO's compile cache cold (first process ever) and warm (every later one), against the
plain call of a warm predictor.

    python benchmarks/bench_openvino_startup.py --out benchmarks/results/openvino_startup.json
    python benchmarks/bench_openvino_startup.py --backend aoti --targets etog,etrg --out benchmarks/results/aoti_startup.json

`--backend aoti` times instead a package compiled ahead of time by AOTInductor (`export_aoti`,
its compile time recorded), loaded with `load_model(file.pt2)` in each new process, next to a new
process running the plain PyTorch model (fp32) from an artifact.

Each process: `load_openvino(file, threads, precision, cache_dir)` (reads the file, checks the
cache entry's SHA-256, compiles or loads the compiled blob), then three `predict()` calls on one
OCID-sized frame; `load_s` + `first_call_s` is the start-up, `plain_call_s` the third call.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from machine import cpu_flags, cpu_model  # noqa: E402

# Each child script loads a predictor (timing the load), then times three predict() calls on one frame
_TIMED_CALLS = r"""
t2 = time.perf_counter()
rng = np.random.default_rng(0)
rgb = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
depth = rng.uniform(0.5, 1.0, (480, 640)).astype(np.float32) if rgs else None
calls = []
for _ in range(3):
    t = time.perf_counter()
    predictor(rgb, "the red mug on the left", depth)
    calls.append(time.perf_counter() - t)
print(json.dumps({"import_s": t1 - t0, "load_s": t2 - t1, "first_call_s": calls[0], "plain_call_s": calls[2]}))
"""

CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
import numpy as np
from groundgrasp.inference import Predictor
from groundgrasp.onnx_export import load_openvino
path, threads, precision, cache = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
rgs = True
t1 = time.perf_counter()
predictor = Predictor(load_openvino(path, threads, precision, cache_dir=cache), precision=precision)
""" + _TIMED_CALLS

# a new process on an AOTInductor package (backend "aoti") or on an artifact (backend "torch")
CHILD_TORCH = r"""
import json, sys, time
t0 = time.perf_counter()
import numpy as np
import torch
from groundgrasp import load_model
from groundgrasp.inference import Predictor
path, threads, backend, rgs = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4] == "1"
torch.set_num_threads(threads)
t1 = time.perf_counter()
predictor = Predictor(load_model(path), backend=backend, frame_cache=0)  # every call pays for its whole frame
""" + _TIMED_CALLS


def _child(code: str, args: list[str]) -> dict:
    proc = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          env={**os.environ, "PYTHONWARNINGS": "ignore"})
    if proc.returncode != 0:
        raise SystemExit(proc.stderr[-2000:])
    row = json.loads(proc.stdout.strip().splitlines()[-1])
    row["startup_beyond_plain_s"] = row["load_s"] + row["first_call_s"] - row["plain_call_s"]
    print(json.dumps(row), flush=True)
    return row


def aoti_rows(a) -> list[dict]:
    """Per target: the export's compile time, then a plain-PyTorch process and `restarts`
    processes on the package."""
    from groundgrasp import create_model
    from groundgrasp.onnx_export import export_aoti

    rows = []
    for target in a.targets.split(","):
        task = {"etog": "res", "etrg": "rgs"}[target]
        torch.manual_seed(0)
        model = create_model(task, "r50", image_size=a.size, **({"depth_weights": None} if task == "rgs" else {}))
        with tempfile.TemporaryDirectory() as tmp:
            artifact = model.save_pretrained(Path(tmp) / target)
            t = time.perf_counter()
            package = export_aoti(model, Path(tmp) / f"{target}.pt2")
            export_s = time.perf_counter() - t
            print(f"{target}: export-aoti {export_s:.0f} s", flush=True)
            rgs = "1" if task == "rgs" else "0"
            rows.append({"target": target, "backend": "torch", **_child(CHILD_TORCH, [str(artifact), str(a.threads), "torch", rgs])})
            for _ in range(a.restarts):
                rows.append({"target": target, "backend": "aoti", "export_s": export_s,
                             **_child(CHILD_TORCH, [str(package), str(a.threads), "aoti", rgs])})
    return rows


def write_report(a, benchmark: str, rows: list[dict]) -> None:
    """The JSON written to --out: what ran, on which CPU (model and flags), and every process's row."""
    report = {"benchmark": benchmark,
              "machine": {"cpu": cpu_model(), "cpu_flags": cpu_flags(), "cores": os.cpu_count(), "threads": a.threads},
              "command": "python benchmarks/bench_openvino_startup.py " + " ".join(sys.argv[1:]),
              "when": time.strftime("%Y-%m-%d"), "processes": rows}
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(report, indent=2) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--precision", default="bf16")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--restarts", type=int, default=3, help="warm-cache processes after the cold one")
    ap.add_argument("--size", type=int, default=416)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--backend", choices=["openvino", "aoti"], default="openvino")
    ap.add_argument("--targets", default="etog,etrg", help="with --backend aoti: etog and / or etrg (RN50)")
    a = ap.parse_args()
    if a.backend == "aoti":
        write_report(a, f"restarted-process start-up, AOTInductor package against plain PyTorch (fp32), RN50, {a.size} px",
                     aoti_rows(a))
        return
    from groundgrasp import create_model
    from groundgrasp.onnx_export import export_onnx

    torch.manual_seed(0)
    model = create_model("rgs", "r50", image_size=a.size, depth_weights=None)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        path = export_onnx(model, Path(tmp) / "etrg_r50.onnx")
        cache = Path(tmp) / "cache"
        for i in range(1 + a.restarts):
            rows.append({"cache": "cold" if i == 0 else "warm",
                         **_child(CHILD, [str(path), str(a.threads), a.precision, str(cache)])})
    write_report(a, f"restarted-process start-up, OpenVINO {a.precision}, ETRG-A RN50 + depth, {a.size} px", rows)


if __name__ == "__main__":
    main()
