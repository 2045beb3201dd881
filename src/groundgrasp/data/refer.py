"""RefCOCO, RefCOCO+ and RefCOCOg read straight from the `refer` toolkit's layout.

    <root>/<dataset>/instances.json       COCO annotations (polygons)
    <root>/<dataset>/refs(<split_by>).p   the refer pickle: a list of refs
    <image_dir>/COCO_train2014_*.jpg      COCO train2014 images

No preprocessing step and no lmdb: masks are decoded with pycocotools when a sample is read.
"""

from __future__ import annotations

import json
import pickle
import random
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from pycocotools import mask as mask_utils
from torch.utils.data import Dataset

from .letterbox import letterbox_image, letterbox_mask
from .tokenizer import tokenize

SPLITS = {"refcoco": ("train", "val", "testA", "testB"), "refcoco+": ("train", "val", "testA", "testB"),
          "refcocog": ("train", "val", "test")}
HOW_TO_GET = (
    "Download the refer annotations (refcoco.zip, refcoco+.zip, refcocog.zip from the refer toolkit, "
    "github.com/lichengunc/refer) and unzip them under {root}/, and the COCO train2014 images "
    "(train2014.zip from cocodataset.org) under {image_dir}/. See data/README.md."
)


class DatasetError(RuntimeError):
    """A dataset folder or sample that cannot be used; the message names the file or ref."""


@dataclass(frozen=True)
class ReferSample:
    ref_id: int
    sent_id: int | None  # None in training: a random sentence is drawn per read
    image_id: int
    ann_id: int


def read_image(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        why = "does not exist" if not path.exists() else "is unreadable or not an image"
        raise DatasetError(f"image {path} {why}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


@lru_cache(maxsize=2)
def _read_annotations(instances: str, refs_file: str, _mtime_a: float, _mtime_b: float):
    """Read once for all splits of a dataset (RefCOCO's instances.json is large); the mtimes
    in the key make an edited file be read again. Callers must not modify what it returns."""
    with open(instances) as f:
        coco = json.load(f)
    with open(refs_file, "rb") as f:
        refs = pickle.load(f)  # the refer toolkit's own format is a pickle
    return coco, refs


def polygons_to_mask(segmentation, h: int, w: int) -> np.ndarray:
    if isinstance(segmentation, list):
        rles = mask_utils.frPyObjects(segmentation, h, w)
        rle = mask_utils.merge(rles)
    elif isinstance(segmentation.get("counts"), list):
        rle = mask_utils.frPyObjects(segmentation, h, w)
    else:
        rle = segmentation
    return mask_utils.decode(rle).astype(np.uint8)


class ReferDataset(Dataset):
    """One item per ref (training, random sentence) or per sentence (evaluation)."""

    def __init__(
        self,
        root: str | Path,
        dataset: str,
        split_by: str,
        split: str,
        image_dir: str | Path,
        image_size: int = 416,
        context_length: int = 17,
        train: bool = False,
        allowed_splits: tuple[str, ...] | None = None,
    ):
        self.root, self.image_dir = Path(root), Path(image_dir)
        self.dataset, self.split, self.train = dataset, split, train
        self.image_size, self.context_length = image_size, context_length
        allowed = allowed_splits or SPLITS.get(dataset)
        if allowed is not None and split not in allowed:
            raise DatasetError(f"unknown split {split!r} for {dataset}; choose one of {list(allowed)}")
        ann_dir = self.root / dataset
        instances, refs_file = ann_dir / "instances.json", ann_dir / f"refs({split_by}).p"
        for f in (instances, refs_file):
            if not f.is_file():
                raise DatasetError(
                    f"{dataset}: missing {f}. Expected layout: {ann_dir}/instances.json, {ann_dir}/refs({split_by}).p, "
                    f"images in {self.image_dir}/. " + HOW_TO_GET.format(root=self.root, image_dir=self.image_dir)
                )
        if not self.image_dir.is_dir():
            raise DatasetError(f"{dataset}: image folder {self.image_dir} does not exist. " + HOW_TO_GET.format(root=self.root, image_dir=self.image_dir))
        coco, refs = _read_annotations(str(instances), str(refs_file), instances.stat().st_mtime, refs_file.stat().st_mtime)
        self.images = {im["id"]: im for im in coco["images"]}
        self.anns = {a["id"]: a for a in coco["annotations"]}
        self.categories = {c["id"]: c["name"] for c in coco.get("categories", [])}
        self.refs = {r["ref_id"]: r for r in refs if r["split"] == split}
        if not self.refs:
            found = sorted({r["split"] for r in refs})
            raise DatasetError(f"{refs_file} has no refs in split {split!r} (it has {found})")
        self.samples: list[ReferSample] = []
        for ref in self.refs.values():
            ann = self.anns.get(ref["ann_id"])
            if ann is None:
                raise DatasetError(f"{refs_file}: ref {ref['ref_id']} points to annotation {ref['ann_id']}, absent from {instances}")
            if not ann.get("segmentation") or ann.get("area", 1) <= 0:
                raise DatasetError(f"{dataset}: ref {ref['ref_id']} (annotation {ann['id']}) has an empty mask")
            sents = ref.get("sentences") or []
            if not sents:
                raise DatasetError(f"{dataset}: ref {ref['ref_id']} has no sentences")
            for s in sents:
                if not s.get("sent", "").strip():
                    raise DatasetError(f"{dataset}: ref {ref['ref_id']} has an empty sentence (sent_id {s.get('sent_id')})")
            if train:
                self.samples.append(ReferSample(ref["ref_id"], None, ref["image_id"], ref["ann_id"]))
            else:
                for i, _ in enumerate(sents):
                    self.samples.append(ReferSample(ref["ref_id"], i, ref["image_id"], ref["ann_id"]))

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> dict[str, Any]:
        s = self.samples[index]
        ref = self.refs[s.ref_id]
        info = self.images[s.image_id]
        img = read_image(self.image_dir / info["file_name"])
        h, w = img.shape[:2]
        mask = polygons_to_mask(self.anns[s.ann_id]["segmentation"], h, w)
        sents = ref["sentences"]
        sent = sents[random.randrange(len(sents))] if s.sent_id is None else sents[s.sent_id]
        image, inverse = letterbox_image(img, self.image_size)
        item = {
            "image": torch.from_numpy(image),
            "tokens": tokenize(sent["sent"], self.context_length),
            "mask": torch.from_numpy(letterbox_mask(mask, self.image_size)).float()[None],
            "sentence": sent["sent"],
            "ref_id": s.ref_id,
            "image_path": str(self.image_dir / info["file_name"]),  # also the frame cache's key
        }
        if not self.train:
            item["orig_mask"] = torch.from_numpy(mask)
            item["inverse_affine"] = torch.from_numpy(inverse)
        return item


def collate(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack tensors of one shape; keep lists of the rest (original masks, sentences)."""
    out: dict[str, Any] = {}
    for k in items[0]:
        vals = [it[k] for it in items]
        if k != "orig_mask" and isinstance(vals[0], torch.Tensor):
            out[k] = torch.stack(vals)
        else:
            out[k] = vals
    return out
