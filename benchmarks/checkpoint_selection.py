"""Which epoch's checkpoint each selection rule would test, and what it scores on the test split.

For runs trained with every epoch's checkpoint kept (`callbacks.checkpoint.save_top_k=-1`), e.g.

    python benchmarks/bench_quickstart.py --rows etrga_depth --seeds 0,1,2 --runs-dir logs/sel \
        --tag sel --extra "callbacks.checkpoint.save_top_k=-1"
    python benchmarks/checkpoint_selection.py logs/sel/etrga_depth@sel_seed* \
        --out benchmarks/results/etrga_checkpoint_selection.json
    python benchmarks/checkpoint_selection.py --rescore <that json> --out <that json>  # rules changed

each `best-epoch*.ckpt` is evaluated (`src/eval.py`, the run's own experiment) on all of the val
split and on the test split, and set beside the per-epoch validation the run logged
(`csv/metrics.csv`, on the slice `trainer.limit_val_batches` gave it). The rules compared pick the
first of tied epochs, as Lightning's checkpoint callback keeps, except the one that breaks ties by
val mIoU, as the ETRG-A task's callback does since 2026-12-24 (`task.monitor_tie_break`). The size of the validation slice
does not change what trains (two short runs with 1 and 3 validation batches ended with identical
weights), so one training run serves every rule.
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import subprocess
import sys
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import cpu_flags, cpu_model  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RULES = {  # name: (per-epoch key, max or min, the key that breaks its ties (higher wins) or None: the first)
    "logged slice, val J@1": ("logged_val_J@1", "max", None),
    "logged slice, val loss": ("logged_val_loss", "min", None),
    "all of val, J@1": ("val_J@1", "max", None),
    "all of val, J@1, ties by val mIoU": ("val_J@1", "max", "val_mIoU"),  # the task's rule since 2026-12-24
    "last epoch": ("epoch", "max", None),
    "test J@1 (oracle)": ("test_J@1", "max", None),
}


def logged_validation(run: Path) -> dict[int, dict]:
    (path,) = run.glob("csv/**/metrics.csv")
    epochs = {}
    for row in csv.DictReader(path.open()):
        if row.get("val/J@1"):
            epochs[int(row["epoch"])] = {"epoch": int(row["epoch"]), "step": int(row["step"]),
                                         "logged_val_J@1": float(row["val/J@1"]), "logged_val_loss": float(row["val/loss"])}
    return epochs


def eval_overrides(run: Path) -> list[str]:
    """The run's own command line (Hydra keeps it), less what only training reads: what
    `src/eval.py` needs to rebuild the run's model and data."""
    args = yaml.safe_load((run / ".hydra" / "overrides.yaml").read_text())
    return [a for a in args if a.split("=")[0] in ("experiment", "task.model.depth", "backbone.weights")]


def evaluated(out: Path, overrides: list[str], splits: list[str]) -> dict[str, dict]:
    """{split: metrics} of `src/eval.py <overrides> splits=[...]`, run into the folder `out`. A folder
    already there is reused only when the config it ran with (its `.hydra/config.yaml`) is the one
    the overrides compose now, splits aside, and it holds every split asked for: an evaluation made
    before a change of the experiment's config (its decoding, say) is made again, not reused."""
    cmd = [sys.executable, str(ROOT / "src" / "eval.py"), *overrides, f"splits=[{','.join(splits)}]"]
    metrics, ran_with = out / "test_metrics.json", out / ".hydra" / "config.yaml"
    if metrics.is_file() and ran_with.is_file():
        now = yaml.safe_load(subprocess.run([*cmd, "--cfg", "job"], cwd=ROOT, check=True, capture_output=True, text=True).stdout)
        then = yaml.safe_load(ran_with.read_text())
        have = json.loads(metrics.read_text())["splits"]
        if {**now, "splits": None} == {**then, "splits": None} and set(splits) <= set(have):
            return have
        print(f"{out}: evaluated with another config or other splits; evaluating again", flush=True)
    subprocess.run([*cmd, f"hydra.run.dir={out}"], cwd=ROOT, check=True, capture_output=True)
    return json.loads(metrics.read_text())["splits"]


def evaluate_epochs(run: Path, epochs: dict[int, dict], extra: list[str] = (), tag: str = "") -> None:
    """Every epoch's checkpoint on val and test, into `eval_[<tag>_]best-epochNNN/` (reused when it
    was made with the same config), with `extra` overrides for `src/eval.py` (a decoding option, say)."""
    args = eval_overrides(run)
    for epoch, row in epochs.items():
        ckpt = run / "checkpoints" / f"best-epoch{epoch:03d}.ckpt"
        out = run / f"eval_{tag + '_' if tag else ''}best-epoch{epoch:03d}"
        splits = evaluated(out, [*args, f"ckpt_path={ckpt}", *extra], ["val", "test"])
        row.update({f"val_{k}": v for k, v in splits["val"].items()})
        row.update({f"test_{k}": v for k, v in splits["test"].items()})


def spread(values: list[float]) -> dict:
    """Values with their mean and sample standard deviation (0 for one value)."""
    return {"values": values, "mean": statistics.mean(values), "sd": statistics.stdev(values) if len(values) > 1 else 0.0}


def write_result(path: Path, **payload) -> None:
    """A results JSON: the command that made it and the CPU it ran on, then `payload`."""
    path.write_text(json.dumps({"command": " ".join(sys.argv), "machine": {"cpu": cpu_model(), "cpu_flags": cpu_flags()},
                                **payload}, indent=1))
    print("wrote", path)


def pick(epochs: dict[int, dict], key: str, mode: str, tie_key: str | None = None) -> int:
    """The epoch a rule tests: the best `key`, the first of equal ones unless `tie_key` (higher wins)
    breaks the tie, as the checkpoint callback does."""
    best = None
    for e in sorted(epochs):
        if best is None:
            best = e
            continue
        new, old = epochs[e][key], epochs[best][key]
        tie_won = tie_key is not None and new == old and epochs[e][tie_key] > epochs[best][tie_key]
        if (new > old if mode == "max" else new < old) or tie_won:
            best = e
    return best


def score_rules(per_run: dict[str, dict[int, dict]]) -> dict:
    """Each rule's picked epoch per run and that epoch's test J@1 (percent), with mean and spread."""
    rules = {}
    for name, (key, mode, tie_key) in RULES.items():
        picks = {run: pick(epochs, key, mode, tie_key) for run, epochs in per_run.items()}
        j1 = [per_run[run][e]["test_J@1"] * 100 for run, e in picks.items()]
        stats = spread(j1)
        rules[name] = {"epochs": picks, "test_J@1": j1, "mean": stats["mean"], "sd": stats["sd"]}
        print(f"{name:36s} epochs {list(picks.values())} test J@1 {[round(x, 1) for x in j1]} "
              f"mean {stats['mean']:.1f} ± {stats['sd']:.1f}")
    return rules


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="*", type=Path)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--extra", default="", help="overrides for src/eval.py, space-separated (e.g. "
                    "task.metrics.grasps_on_predicted_mask=true); the logged-slice rules stay the run's own")
    ap.add_argument("--tag", default="", help="names the evaluation folders of --extra: eval_<tag>_best-epochNNN/")
    ap.add_argument("--rescore", type=Path, help="a results JSON this script wrote: apply today's rules to its "
                    "per-epoch figures (nothing is evaluated; the machine that measured them is kept)")
    a = ap.parse_args()
    if a.rescore:
        if a.runs or a.extra:
            ap.error("--rescore reads its figures from the JSON: no runs, no --extra")
        old = json.loads(a.rescore.read_text())
        per_run = {run: {int(e): row for e, row in epochs.items()} for run, epochs in old["per_epoch"].items()}
        rules = score_rules(per_run)
        if a.out:
            a.out.write_text(json.dumps({"command": old["command"], "rescored_by": " ".join(sys.argv),
                                         "machine": old["machine"], "rules": rules, "per_epoch": per_run}, indent=1))
            print("wrote", a.out)
        return
    if not a.runs:
        ap.error("give the run folders (or --rescore <json>)")
    if a.extra and not a.tag:
        ap.error("--extra needs a --tag, so its evaluations do not mix with the plain ones")
    per_run = {}
    for run in a.runs:
        epochs = logged_validation(run)
        evaluate_epochs(run, epochs, a.extra.split(), a.tag)
        per_run[run.name] = epochs
    rules = score_rules(per_run)
    if a.out:
        write_result(a.out, rules=rules, per_epoch=per_run)


if __name__ == "__main__":
    main()
