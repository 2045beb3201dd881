"""What every benchmark records about the machine it ran on (these machines differ: some CPUs
have AMX, some only AVX-512 BF16)."""

from __future__ import annotations

import json
import platform
import subprocess
from pathlib import Path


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


def write_json(path, obj) -> None:
    """Write a results file whole or not at all: an interrupted benchmark leaves the old one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    tmp.replace(path)
