"""What every benchmark records about the machine it ran on (these machines differ: some CPUs
have AMX, some only AVX-512 BF16)."""

from __future__ import annotations

import platform
import statistics
import subprocess
import time


def _lscpu(field: str) -> str:
    """One field of `lscpu` ("" where lscpu or the field is missing)."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    except OSError:
        return ""
    return next((line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith(field + ":")), "")


def cpu_flags() -> list[str]:
    """The lscpu flags that decide CPU inference speed (AMX, AVX-512, AVX2, FMA)."""
    return sorted(f for f in _lscpu("Flags").split() if f.startswith(("amx", "avx512")) or f in ("avx2", "fma"))


def cpu_model() -> str:
    """lscpu's model name, e.g. "AMD EPYC" (results from several machines end up in one file)."""
    return _lscpu("Model name") or platform.processor()


def gemm_gflops(threads: int, size: int = 1024, repeats: int = 7) -> float:
    """This machine's fp32 matrix-product rate with `threads` threads, GFLOP/s (median of
    `repeats` timings of a `size`-wide product): about the most a training step's convolutions
    and matrix products can reach here, so steps x a step's GFLOP / this rate bounds a run's
    training time from below whatever the kernels."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        a, b = torch.randn(size, size), torch.randn(size, size)
        for _ in range(3):
            a @ b
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            for _ in range(5):
                a @ b
            times.append((time.perf_counter() - t) / 5)
    finally:
        torch.set_num_threads(before)
    return 2 * size**3 / statistics.median(times) / 1e9
