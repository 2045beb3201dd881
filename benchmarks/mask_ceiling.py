"""How well can a mask be scored at all when it is predicted from a coarse feature grid?

The decoder's f_c lives on a stride-16 grid and the projector only upsamples it (no skip from
finer features), so mask boundaries are bounded by that grid. This takes each ground-truth mask,
letterboxed to the model's input size, averages it over the grid cells (stride 16, or stride 4
for the projector's output), upsamples it back bilinearly, warps it to the original image and
scores it with the evaluation's own threshold: the mIoU a model would reach with perfect
grounding and perfect mask logits at that resolution. No training involved.

    python benchmarks/mask_ceiling.py --out benchmarks/results/mask_ceiling.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from groundgrasp.data.letterbox import unletterbox_probs


def ceiling(ds, size: int, stride: int, every: int, threshold: float = 0.35) -> float:
    ious = []
    for i in range(0, len(ds), every):
        item = ds[i]
        low = F.adaptive_avg_pool2d(item["mask"][None], size // stride)
        up = F.interpolate(low, size=(size, size), mode="bilinear")[0]
        probs = unletterbox_probs(up, item["inverse_affine"][None], [tuple(item["orig_mask"].shape)])[0]
        pred, gt = np.asarray(probs) > threshold, item["orig_mask"].numpy() > 0
        ious.append(float((pred & gt).sum()) / max(float((pred | gt).sum()), 1.0))
    return float(np.mean(ious))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--res-root", default="data/synthetic_res")
    ap.add_argument("--ocid-root", default="data/synthetic_ocid_vlg")
    ap.add_argument("--every", type=int, default=3, help="score every n-th validation sentence")
    ap.add_argument("--out", default="benchmarks/results/mask_ceiling.json")
    a = ap.parse_args()
    from groundgrasp.data.ocid_vlg import OCIDVLGDataset
    from groundgrasp.data.refer import ReferDataset

    rows = []
    for size in (224, 320):
        ds = ReferDataset(a.res_root, "synthetic_res", "unc", "val", Path(a.res_root) / "images" / "train2014", image_size=size)
        for stride in (16, 4):
            rows.append({"data": "synthetic RefCOCO val", "image_size": size, "stride": stride, "mIoU_ceiling": ceiling(ds, size, stride, a.every)})
            print(rows[-1], flush=True)
    for size in (160, 224, 320):
        ds = OCIDVLGDataset(a.ocid_root, split="val", image_size=size, with_depth=False)
        for stride in (16, 4):
            rows.append({"data": "synthetic OCID-VLG val", "image_size": size, "stride": stride, "mIoU_ceiling": ceiling(ds, size, stride, a.every)})
            print(rows[-1], flush=True)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps({"threshold": 0.35, "rows": rows}, indent=2))


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
