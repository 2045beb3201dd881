"""ETRG-A's grasps given the referred object: test J@1 / J@Any with the grasps decoded only on the
ground-truth mask, beside the same checkpoint's ordinary decoding.

The issue's diagnostic for a missed grasp target: how much of the miss is grounding (which object)
and how much the grasp maps themselves. Pass the checkpoints to score (one per run, e.g. the epoch
the quickstart's rule tests):

    python benchmarks/given_mask.py logs/sel/etrga_depth@sel_seed0/checkpoints/best-epoch005.ckpt ... \
        --out benchmarks/results/etrga_given_mask.json

Each is evaluated on the test split by `src/eval.py` with the run's own experiment, once as is and
once with `task.metrics.grasps_within_gt_mask=true` (the quality map multiplied by the object's
mask before the peaks are taken). An evaluation folder already written is reused when it was made
with the same config (`eval_best-epochNNN/` from `checkpoint_selection.py` counts for the ordinary
one); one made with another (an older decoding, say) is evaluated again.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from checkpoint_selection import eval_overrides, evaluated, spread, write_result  # noqa: E402

MODES = {"as decoded": [], "given the object's mask": ["task.metrics.grasps_within_gt_mask=true"]}


def test_split(ckpt: Path, extra: list[str], out: Path) -> dict:
    """The checkpoint's test-split metrics, evaluated into `out` unless it holds them, made with
    the same config (`checkpoint_selection.evaluated`)."""
    return evaluated(out, [*eval_overrides(ckpt.parent.parent), f"ckpt_path={ckpt}", *extra], ["test"])["test"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", nargs="+", type=Path)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    per_ckpt, summary = {}, {}
    for ckpt in a.checkpoints:
        if not ckpt.is_file():
            sys.exit(f"given_mask.py: no checkpoint at {ckpt}")
        run, stem = ckpt.parent.parent, ckpt.stem
        folders = {"as decoded": run / f"eval_{stem}", "given the object's mask": run / f"eval_given_mask_{stem}"}
        per_ckpt[str(ckpt)] = {mode: test_split(ckpt, extra, folders[mode]) for mode, extra in MODES.items()}
    for mode in MODES:
        summary[mode] = {}
        for metric in ("J@1", "J@Any", "mIoU"):
            summary[mode][metric] = spread([m[mode][metric] * 100 for m in per_ckpt.values()])
        s = summary[mode]
        print(f"{mode:24s} test J@1 {[round(v, 1) for v in s['J@1']['values']]} mean {s['J@1']['mean']:.1f} ± {s['J@1']['sd']:.1f}"
              f"   J@Any {s['J@Any']['mean']:.1f} ± {s['J@Any']['sd']:.1f}")
    if a.out:
        write_result(a.out, summary=summary, per_checkpoint=per_ckpt)


if __name__ == "__main__":
    main()
