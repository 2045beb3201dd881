"""The paper's Table II in miniature: every fusion variant trained on the mini CLIP, one table.

    python benchmarks/table_variants.py etog                 # ETOG rows, seeds 0,1,2 (200 steps)
    python benchmarks/table_variants.py etrga --seeds 0      # ETRG-A (no depth: the alternatives have none)
    python benchmarks/table_variants.py etog --steps 1000 --out /tmp/t.json   # another budget: its own table

Each row is `python src/train.py experiment=<quickstart> variant=<row> seed=<s>
trainer.max_steps=<steps>` in its own process (a fixed step budget, so a seed's numbers are the
same on every rerun on one CPU and drift only by float rounding on another; times and memory
depend on the machine, which each run records). Writes
benchmarks/results/table_<name>.json and .md: trainable parameters, the metrics (mean ± std over
seeds), training wall time and peak RSS, with the paper's own numbers beside them where it
reports the row (marked as the paper's; RefCOCO val mIoU / OCID-VLG J@1 on OpenAI CLIPs, not
comparable in value, only in order). Run it on an idle machine: the times are measured.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_quickstart import run_training  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = ("paper", "no_fl", "decoder_only", "bridger", "pwam", "full")

# table -> (experiment, extra overrides, reported (split, metric) pairs, default steps). The
# defaults are the committed tables' recipes, so the bare command adds seeds to them. fp32 is pinned:
# `trainer.precision=auto` would run bf16 on a CPU with AMX and fp32 elsewhere, and a table gets its
# seeds from several machines. ETOG: the quickstart cut to 200 steps (warm-up 20 of them) at
# 224 px, its image size when the table was made (160 px since 2026-12-18); ETRG-A: w/o depth
# (the alternatives have no depth stream) at the former quickstart's 450 steps.
TABLES = {
    "etog": ("quickstart", ["trainer.precision=32-true", "task.scheduler.warmup_steps=20", "backbone.image_size=224"],
             [("val", "mIoU"), ("val", "oIoU")], 200),
    "etrga": ("quickstart_rgs", ["task.model.depth=false", "trainer.precision=32-true"],
              [("test", "mIoU"), ("test", "J@1"), ("test", "J@Any")], 450),
}

# The paper's rows where it reports them. None: not reported, or not read here (the paper's
# Table II is not in the release's READMEs; fill these from arXiv 2409.19457 when checked).
PAPER = {
    "etog": {"paper": "RN50 RefCOCO val mIoU 72.31 (release README)"},
    "etrga": {"paper": "RN50 OCID-VLG J@1 89.06 (release README)"},
}


def summarise(runs: list[dict], metrics: list[tuple[str, str]]) -> dict:
    out = {}
    for split, name in metrics:
        vals = [100 * float(r["test_metrics"]["splits"][split][name]) for r in runs]
        out[f"{split}/{name}"] = {"mean": round(statistics.mean(vals), 2),
                                  "std": round(statistics.stdev(vals), 2) if len(vals) > 1 else 0.0,
                                  "values": [round(v, 2) for v in vals]}
    out["trainable"] = runs[0]["parameters"].get("trainable")
    out["adapter"] = runs[0]["parameters"].get("adapter")
    out["wall_s_median"] = statistics.median(r["wall_s"] for r in runs)
    out["peak_rss_mb_median"] = statistics.median(r["peak_rss_mb"] for r in runs)
    return out


def markdown(table: str, results: dict) -> str:
    metrics = [f"{s}/{m}" for s, m in TABLES[table][2]]
    head = ["variant", "seeds", "trainable params", "fusion params", *metrics, "wall time (train + test)", "peak RSS", "paper"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row, r in results["rows"].items():
        s = r["summary"]
        cells = [row, str(len(r["runs"])), f"{s['trainable']:,}", f"{s['adapter']:,}",
                 *[f"{s[m]['mean']:.1f} ± {s[m]['std']:.1f}" for m in metrics],
                 f"{s['wall_s_median']:.0f} s", f"{s['peak_rss_mb_median']:.0f} MB", PAPER[table].get(row, "")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def machines_line(results: dict) -> str:
    """Which CPUs the runs ran on: wall times and peak memory depend on it, the metrics (fp32) only
    within float rounding."""
    seen: dict[str, list[str]] = {}
    for row, r in results["rows"].items():
        for run in r["runs"]:
            m = run.get("machine") or {}
            name = f"{m.get('cpu') or 'CPU'} ({', '.join(m.get('cpu_flags', [])) or 'flags not recorded'})"
            seen.setdefault(name, []).append(f"{row}/{run['seed']}")
    return "Machines (runs as variant/seed): " + "; ".join(f"{k}: {', '.join(v)}" for k, v in seen.items())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("table", choices=sorted(TABLES))
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, from {list(VARIANTS)}")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--steps", type=int, default=None, help="training steps per run (default: the table's)")
    ap.add_argument("--extra", default="", help="overrides added to every run (space-separated), e.g. trainer.precision=32-true")
    ap.add_argument("--runs-dir", default="logs/table_variants")
    ap.add_argument("--render", action="store_true", help="only rewrite the .md from the JSON (no runs)")
    ap.add_argument("--out", default=None, help="JSON path (default benchmarks/results/table_<table>_mini.json)")
    a = ap.parse_args()
    variants = [v for v in a.variants.split(",") if v]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variants {unknown}; choose from {list(VARIANTS)}")
    experiment, extra, metrics, steps = TABLES[a.table]
    steps = a.steps or steps
    out_path = ROOT / (a.out or f"benchmarks/results/table_{a.table}_mini.json")
    results = json.loads(out_path.read_text()) if out_path.is_file() else {"rows": {}}
    if a.render:  # the table as it was run
        steps, extra = results.get("steps", steps), results.get("extra", [])
    elif results.get("steps", steps) != steps:
        raise SystemExit(f"{out_path} holds runs of {results['steps']} steps; pass --out for a table of {steps}")
    extra = extra if a.render else [*extra, *a.extra.split()]
    if results.get("extra", extra) != extra:
        raise SystemExit(f"{out_path} holds runs with overrides {results['extra']}; pass --out for a table with {extra}")
    # Seeds are added in later sessions, on other CPUs: every run keeps its own machine (runs
    # from before per-run records get the table's one, the machine they all ran on then).
    for row in results["rows"].values():
        for run in row["runs"]:
            run.setdefault("machine", results.get("machine"))
    results.update({"table": a.table, "steps": steps, "experiment": experiment, "extra": extra})
    results.pop("machine", None)
    runs_dir = (ROOT / a.runs_dir).resolve()
    runs_dir.mkdir(parents=True, exist_ok=True)

    def write_md() -> None:
        out_path.with_suffix(".md").write_text(
            f"Table II in miniature: {a.table}, mini CLIP, {steps} steps (`{experiment}` recipe"
            f"{', ' + ' '.join(extra) if extra else ''}), 2-core CPU\n\n{markdown(a.table, results)}\n\n"
            f"{machines_line(results)}\n")

    if a.render:
        write_md()
        print(markdown(a.table, results))
        return
    # seeds outermost: an interrupted table has every row at the seeds it finished
    for seed in (int(s) for s in a.seeds.split(",")):
        for variant in variants:
            run = run_training(runs_dir / f"{a.table}_{variant}_seed{seed}",
                               [f"experiment={experiment}", f"variant={variant}", f"seed={seed}", f"trainer.max_steps={steps}", *extra],
                               seed)
            runs = [r for r in results["rows"].get(variant, {}).get("runs", []) if r["seed"] != seed] + [run]
            runs.sort(key=lambda r: r["seed"])
            results["rows"][variant] = {"runs": runs, "summary": summarise(runs, metrics)}
            results["rows"] = {v: results["rows"][v] for v in VARIANTS if v in results["rows"]}  # table order
            out_path.parent.mkdir(parents=True, exist_ok=True)
            tmp = out_path.with_suffix(".json.tmp")
            tmp.write_text(json.dumps(results, indent=2))
            os.replace(tmp, out_path)  # the runs so far survive an interrupted benchmark
            write_md()
            print(markdown(a.table, {"rows": {variant: results["rows"][variant]}}), flush=True)
    print(markdown(a.table, results))


if __name__ == "__main__":
    main()
