"""Where an ETOG checkpoint loses its mIoU: on the wrong object, or on the mask of the right one.

Each sentence's predicted mask (the evaluation's threshold 0.35, warped back to the image's own
size, exactly as the test scores it) is assigned to the annotated object of its image that it
covers most pixels of:

- `target`: the referred object (then its IoU is a question of mask quality),
- `same_category`: another object of the referred one's category (the sentence's colour, shape
  or position was not used to tell them apart),
- `landmark`: an object of another category that the sentence names (in "the mug to the left
  of the bowl", the bowl),
- `other_category`: any other object of another category,
- `nothing`: no predicted pixel on any object (an empty or background-only mask).

Reported overall and per expression kind (the synthetic data's `kind` of each sentence:
category, colour, shape, absolute position, relation to another object; "unknown" on data that
does not record it, such as the real RefCOCO): how many sentences, their mIoU, the share of each
assignment, and the mIoU of the sentences assigned to their target. The last is what the
checkpoint's masks score where its grounding is right; (1 - share on target) x that figure is
about what wrong grounding costs.

    python benchmarks/etog_error_analysis.py --ckpt <run>/checkpoints/best-epoch004.ckpt \
        --split val --out benchmarks/results/etog_error_analysis.json
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import cpu_flags, cpu_model, write_json  # noqa: E402

ASSIGNMENTS = ("target", "same_category", "landmark", "other_category", "nothing")


def assign(pred: np.ndarray, target_ann: int, image_anns: dict[int, np.ndarray], category: dict[int, int],
           names: dict[int, str], sentence: str) -> str:
    """Which object the binary mask `pred` covers most of (see the module docstring)."""
    best, best_pixels = None, 0
    for ann_id, mask in image_anns.items():
        pixels = int(np.count_nonzero(pred & mask))
        if pixels > best_pixels:
            best, best_pixels = ann_id, pixels
    if best is None:
        return "nothing"
    if best == target_ann:
        return "target"
    if category[best] == category[target_ann]:
        return "same_category"
    return "landmark" if f" {names[category[best]]} " in f" {sentence} " else "other_category"


def summarise(records: list[dict]) -> dict:
    ious = np.array([r["iou"] for r in records])
    on_target = [r["iou"] for r in records if r["assigned"] == "target"]
    counts = collections.Counter(r["assigned"] for r in records)
    return {
        "sentences": len(records),
        "mIoU": round(100 * float(ious.mean()), 2),
        "Prec@0.5": round(100 * float((ious > 0.5).mean()), 2),
        "share": {a: round(100 * counts[a] / len(records), 2) for a in ASSIGNMENTS},
        "mIoU_where_on_target": round(100 * float(np.mean(on_target)), 2) if on_target else None,
    }


def analyse(ckpt: Path, split: str, threads: int, batch_size: int, limit: int | None) -> dict:
    from omegaconf import OmegaConf

    from groundgrasp.data.letterbox import unletterbox_probs
    from groundgrasp.data.refer import ReferDataset, collate, polygons_to_mask
    from groundgrasp.hub.loading import load_model

    torch.set_num_threads(threads)
    run_dir = ckpt.parent.parent
    cfg = OmegaConf.load(run_dir / "config.yaml")  # the run's own data settings
    if cfg.task.name != "res":
        raise SystemExit(f"{ckpt}: a task={cfg.task.name} run; this analysis is for ETOG (task=res)")
    d = cfg.data
    ds = ReferDataset(d.root, d.dataset, d.split_by, split, d.image_dir, image_size=int(cfg.backbone.image_size),
                      context_length=int(cfg.backbone.context_length))
    model = load_model(ckpt).eval()
    by_image: dict[int, list[int]] = collections.defaultdict(list)
    for ann in ds.anns.values():
        by_image[ann["image_id"]].append(ann["id"])
    category = {a["id"]: a["category_id"] for a in ds.anns.values()}
    n = len(ds) if limit is None else min(limit, len(ds))
    records: list[dict] = []
    image_masks: dict[int, dict[int, np.ndarray]] = {}
    start = time.perf_counter()
    with torch.inference_mode():
        for lo in range(0, n, batch_size):
            idx = list(range(lo, min(lo + batch_size, n)))
            batch = collate([ds[i] for i in idx])
            out = model(batch["image"], batch["tokens"], None)
            probs = torch.sigmoid(out.logits.float())[:, 0]
            sizes = [m.shape for m in batch["orig_mask"]]
            for i, p, gt in zip(idx, unletterbox_probs(probs, batch["inverse_affine"], sizes), batch["orig_mask"]):
                s = ds.samples[i]
                info = ds.images[s.image_id]
                h, w = info["height"], info["width"]
                pred, target = p.numpy() > 0.35, gt.numpy() > 0
                union = np.count_nonzero(pred | target)
                iou = np.count_nonzero(pred & target) / union if union else 0.0
                if s.image_id not in image_masks:  # an image's sentences come in a run: decode its objects once per run
                    image_masks.clear()
                    image_masks[s.image_id] = {a: polygons_to_mask(ds.anns[a]["segmentation"], h, w) > 0
                                               for a in by_image[s.image_id]}
                masks = image_masks[s.image_id]
                sentence = ds.refs[s.ref_id]["sentences"][s.sent_id]
                records.append({"kind": sentence.get("kind", "unknown"), "iou": float(iou),
                                "assigned": assign(pred, s.ann_id, masks, category, ds.categories, sentence["sent"])})
    kinds = sorted({r["kind"] for r in records})
    return {
        "checkpoint": str(ckpt),
        "split": split,
        "threshold": 0.35,
        "all": summarise(records),
        "by_kind": {k: summarise([r for r in records if r["kind"] == k]) for k in kinds},
        "seconds": round(time.perf_counter() - start, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", type=Path, required=True, action="append",
                    help="an ETOG run's checkpoint (<run>/checkpoints/*.ckpt; the run's config.yaml names its data); repeat for several")
    ap.add_argument("--label", action="append", help="a name per --ckpt, in the same order (default: the run folder's name)")
    ap.add_argument("--split", default="val")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--limit", type=int, help="only the split's first n sentences (a quick look)")
    ap.add_argument("--out", type=Path, help="a JSON file; each --label is a key of its `runs`, kept alongside the file's others")
    a = ap.parse_args()
    labels = a.label or [c.parent.parent.name for c in a.ckpt]
    if len(labels) != len(a.ckpt):
        ap.error(f"{len(a.ckpt)} --ckpt but {len(labels)} --label")
    result = json.loads(a.out.read_text()) if a.out and a.out.is_file() else {"runs": {}}
    result["machine"] = {"cpu": cpu_model(), "cpu_flags": cpu_flags()}
    for label, ckpt in zip(labels, a.ckpt):
        r = analyse(ckpt, a.split, a.threads, a.batch_size, a.limit)
        result["runs"][label] = r
        print(f"{label} ({r['split']}, {r['all']['sentences']} sentences)")
        print(f"  {'kind':<10} {'n':>5} {'mIoU':>6} {'P@0.5':>6} " + " ".join(f"{x:>15}" for x in ASSIGNMENTS) + "  mIoU on target")
        for kind, s in [("all", r["all"]), *r["by_kind"].items()]:
            print(f"  {kind:<10} {s['sentences']:>5} {s['mIoU']:>6.1f} {s['Prec@0.5']:>6.1f} "
                  + " ".join(f"{s['share'][x]:>14.1f}%" for x in ASSIGNMENTS) + f"  {s['mIoU_where_on_target']}")
    if a.out:
        write_json(a.out, result)


if __name__ == "__main__":
    main()
