"""The quickstarts over several seeds, on the pretrained mini CLIP and on its random init.

Each run is `python src/train.py experiment=<name> seed=<s> <overrides>` in its own process
(its own run folder under --runs-dir); the table takes each run's test_metrics.json, its wall
time and peak RSS. Every quickstart trains a fixed number of steps, so the metrics of a seed
are the same on any machine; only the times depend on it. Run it on an idle machine:

    python benchmarks/bench_quickstart.py --rows etog,etog_random --seeds 0,1,2 \
        --out benchmarks/results/quickstart_mini.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import cpu_flags, cpu_model  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

# ETRG-B: the model's and the random-object baseline's success on the same scenes, the model's grounding,
# and (runs with task.evaluation.given_mask=true) its success with the argmax kept on the target's mask
_RGA = [("model/average", "success"), ("model/average", "grounding"), ("random object/average", "success"),
        ("model, target mask given/average", "success")]

# row name -> (experiment, extra overrides, what to report: (split, metric) pairs)
ROWS: dict[str, tuple[str, list[str], list[tuple[str, str]]]] = {
    "etog": ("quickstart", [], [("val", "mIoU"), ("testA", "mIoU"), ("testB", "mIoU")]),
    "etog_tiny_random": ("quickstart", ["backbone=tiny"], [("val", "mIoU"), ("testA", "mIoU"), ("testB", "mIoU")]),
    "etog_random": ("quickstart", ["backbone.weights=null"], [("val", "mIoU"), ("testA", "mIoU"), ("testB", "mIoU")]),
    "etrga_depth": ("quickstart_rgs", [], [("test", "mIoU"), ("test", "J@1"), ("test", "J@Any")]),
    "etrga_depth_random": ("quickstart_rgs", ["backbone.weights=null"], [("test", "mIoU"), ("test", "J@1"), ("test", "J@Any")]),
    "etrga_no_depth": ("quickstart_rgs", ["task.model.depth=false"], [("test", "mIoU"), ("test", "J@1"), ("test", "J@Any")]),
    "etrga_no_depth_random": ("quickstart_rgs", ["task.model.depth=false", "backbone.weights=null"],
                              [("test", "mIoU"), ("test", "J@1"), ("test", "J@Any")]),
    "etrgb": ("quickstart_rga", [], _RGA),
    "etrgb_random": ("quickstart_rga", ["backbone.weights=null"], _RGA),
}




def run_one(row: str, seed: int, runs_dir: Path, extra: list[str], tag: str = "") -> dict:
    experiment, overrides, _ = ROWS[row]
    return run_training(runs_dir / f"{row}{tag}_seed{seed}", [f"experiment={experiment}", f"seed={seed}", *overrides, *extra], seed)


def run_training(out: Path, overrides: list[str], seed: int) -> dict:
    """`python src/train.py <overrides>` in its own process and run folder `out`: its test
    metrics, parameter counts, wall time and peak RSS."""
    cmd = [sys.executable, "src/train.py", f"hydra.run.dir={out}", *overrides]
    print("+", " ".join(cmd), flush=True)
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=open(out.with_suffix(".log"), "w"), stderr=subprocess.STDOUT)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.monotonic() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed; see {out.with_suffix('.log')}")
    metrics = json.loads((out / "test_metrics.json").read_text())
    params = json.loads((out / "run_record.json").read_text()).get("parameters", {})
    return {"seed": seed, "command": " ".join(cmd[1:]), "wall_s": round(wall, 1), "peak_rss_mb": round(usage.ru_maxrss / 1024, 1),
            "machine": machine(), "precision": precision_that_ran(out), "parameters": params, "test_metrics": metrics}


def precision_that_ran(out: Path) -> dict:
    """What `trainer.precision=auto` (and ETRG-B's `task.online.bf16=auto`) resolved to, from the
    run's config.yaml: the same command runs bf16 on one CPU and fp32 on another."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(out / "config.yaml")
    online = OmegaConf.select(cfg, "task.online.bf16")
    return {"trainer": str(OmegaConf.select(cfg, "trainer.precision")), **({"online_bf16": bool(online)} if online is not None else {})}


def machine() -> dict:
    """Which CPU a run's wall time comes from (rows are run in several sessions, on different machines)."""
    return {"cpu": cpu_model(), "cpu_flags": cpu_flags(), "cores": os.cpu_count()}


def metric(run: dict, split: str, name: str) -> float:
    m = run["test_metrics"]
    table = m["splits"] if "splits" in m else m["scenarios"]  # task=rga: {policy: {scenario: ...}}
    for part in split.split("/"):
        table = table[part]
    return float(table[name])


def summarise(row: str, runs: list[dict]) -> dict:
    out = {}
    for split, name in ROWS[row.split("@")[0]][2]:
        try:
            vals = [100 * metric(r, split, name) for r in runs]
        except KeyError:  # not measured by every run of the row (e.g. the ground-truth-mask policy)
            continue
        out[f"{split}/{name}"] = {"mean": round(statistics.mean(vals), 2),
                                  "std": round(statistics.stdev(vals), 2) if len(vals) > 1 else 0.0,
                                  "values": [round(v, 2) for v in vals]}
    out["wall_s_median"] = statistics.median(r["wall_s"] for r in runs)
    return out


def markdown(results: dict) -> str:
    lines = []
    for row, r in results["rows"].items():
        cells = [f"{k} {v['mean']:.1f} ± {v['std']:.1f}" for k, v in r["summary"].items() if isinstance(v, dict)]
        lines.append(f"| {row} | {len(r['runs'])} | " + " | ".join(cells) + f" | {r['summary']['wall_s_median']:.0f} s |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", default="etog,etog_random", help=f"comma-separated, from {sorted(ROWS)}")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--runs-dir", default="logs/bench_quickstart")
    ap.add_argument("--out", default="benchmarks/results/quickstart_mini.json")
    ap.add_argument("--extra", default="", help="overrides added to every run (space-separated)")
    ap.add_argument("--tag", default="", help="stored as row@tag (e.g. --tag 2x --extra trainer.max_steps=2000)")
    a = ap.parse_args()
    rows = [r for r in a.rows.split(",") if r]
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        raise SystemExit(f"unknown rows {unknown}; choose from {sorted(ROWS)}")
    runs_dir = (ROOT / a.runs_dir).resolve()
    runs_dir.mkdir(parents=True, exist_ok=True)
    out_path = ROOT / a.out
    results = json.loads(out_path.read_text()) if out_path.is_file() else {"rows": {}}
    results.update({"machine": {**machine(), "python": platform.python_version()}})  # the last writer's; each run has its own
    for row in rows:
        tag = f"@{a.tag}" if a.tag else ""
        for seed in a.seeds.split(","):
            run = run_one(row, int(seed), runs_dir, a.extra.split(), tag)
            # merge with the row's earlier runs of other seeds (seeds may be run in several sessions)
            if out_path.is_file():  # re-read: another benchmark may have written rows (or notes) meanwhile
                results = {**json.loads(out_path.read_text()), "machine": results["machine"]}
            earlier = [r for r in results["rows"].get(row + tag, {}).get("runs", []) if r["seed"] != run["seed"]]
            runs = sorted([*earlier, run], key=lambda r: r["seed"])
            results["rows"][row + tag] = {"runs": runs, "summary": summarise(row + tag, runs)}
            out_path.parent.mkdir(parents=True, exist_ok=True)
            tmp = out_path.with_suffix(".json.tmp")
            tmp.write_text(json.dumps(results, indent=2))
            os.replace(tmp, out_path)  # written after every seed: the runs so far survive an interrupted benchmark
        print(markdown({"rows": {row + tag: results["rows"][row + tag]}}), flush=True)
    print(markdown(results))


if __name__ == "__main__":
    main()
