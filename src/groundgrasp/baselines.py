"""Reference points for a RES split: the mIoU of picking a random object of the scene.

    python -m groundgrasp.baselines --root data/synthetic_res --dataset synthetic_res --split val
"""

from __future__ import annotations

import argparse

import numpy as np

from .data.refer import ReferDataset, polygons_to_mask


def random_object_miou(ds: ReferDataset, seed: int = 0) -> float:
    """Mean IoU (the release's arithmetic) when the prediction is a random object's mask."""
    rng = np.random.default_rng(seed)
    by_image: dict[int, list[int]] = {}
    for ann in ds.anns.values():
        by_image.setdefault(ann["image_id"], []).append(ann["id"])
    ious = []
    for s in ds.samples:
        info = ds.images[s.image_id]
        h, w = info["height"], info["width"]
        gt = polygons_to_mask(ds.anns[s.ann_id]["segmentation"], h, w).astype(bool)
        pick = by_image[s.image_id][rng.integers(len(by_image[s.image_id]))]
        pred = polygons_to_mask(ds.anns[pick]["segmentation"], h, w).astype(bool)
        ious.append((gt & pred).sum() / ((gt | pred).sum() + 1e-6))
    return float(np.mean(ious))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--root", default="data/synthetic_res")
    ap.add_argument("--dataset", default="synthetic_res")
    ap.add_argument("--split", default="val")
    ap.add_argument("--split-by", default="unc")
    ap.add_argument("--image-dir", default=None)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    image_dir = a.image_dir or f"{a.root}/images/train2014"
    ds = ReferDataset(a.root, a.dataset, a.split_by, a.split, image_dir, allowed_splits=(a.split,))
    print(f"random-object baseline on {a.dataset}/{a.split} ({len(ds)} sentences): mIoU {random_object_miou(ds, a.seed):.4f}")


if __name__ == "__main__":
    main()
