"""benchmarks/gpu_check.py, the GPU check of issue 14, in its CPU dry run: every section runs and
writes its JSON, so the script is known to work before a GPU is lent."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_gpu_check_dry_run_writes_every_section(tmp_path):
    out = tmp_path / "gpu_check.json"
    proc = subprocess.run([sys.executable, "benchmarks/gpu_check.py", "--dry-run", "--out", str(out)], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(out.read_text())
    assert r["errors"] == [] and r["machine"]["device"] == "cpu"
    got = {(row["impl"], row["target"], row["mode"]) for row in r["rows"]}
    assert got == {("ours", t, m) for t in ("etog", "etrg") for m in ("fp32", "bf16")}
    for row in r["rows"]:
        assert row["train_samples_per_s"] > 0 and row["train_peak_mb"] > 0
        assert 0 < row["infer_b1_p50_ms"] <= row["infer_b1_p90_ms"] and row["infer_b2_p50_ms"] > 0
    ddp = r["ddp"]
    assert ddp["ok"] and ddp["world_size"] == 2 and ddp["backend"] == "gloo", ddp
    assert all(rank["frozen_clip_unchanged"] and rank["trainable_tensors_moved"] > 0 for rank in ddp["ranks"])


def test_gpu_check_without_a_gpu_says_so():
    import torch

    if torch.cuda.is_available():
        pytest.skip("a CUDA device is visible: the full check would start instead of refusing")
    proc = subprocess.run([sys.executable, "benchmarks/gpu_check.py", "--targets", "etog"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "no CUDA device is visible" in proc.stderr and "--dry-run" in proc.stderr
