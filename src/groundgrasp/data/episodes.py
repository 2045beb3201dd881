"""ETRG-B training samples from collected grasp episodes (groundgrasp.sim.collect).

Each episode gives one sample: the heightmap view, its instruction, the executed (pixel,
rotation) and label 1 if the referred object was lifted, else 0. An episode whose grasp lifted
another object also gives a second, positive sample under the instruction relabelled to the
object actually lifted (hindsight relabelling: most early grasps land on the wrong object).
"""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from .datamodule import _GroundingDataModule
from .letterbox import CLIP_MEAN, CLIP_STD
from .tokenizer import tokenize


def heightmap_inputs(rgb: np.ndarray, height: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(3, S, S) CLIP-normalised colour and (1, S, S) depth from a square top-down view.

    The depth branch gets what ETRG-A's gets, 1 - d / max(d), with d the camera's metric depth
    (camera height minus the heightmap): table 0, object tops > 0."""
    from ..sim.grasping import CAMERA_Z

    if rgb.shape[0] != rgb.shape[1]:
        raise ValueError(f"a heightmap view is square, got {rgb.shape[:2]}")
    if rgb.shape[0] != size:
        rgb = cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)
        height = cv2.resize(height.astype(np.float32), (size, size), interpolation=cv2.INTER_NEAREST)
    image = ((rgb.astype(np.float32) / 255.0 - CLIP_MEAN) / CLIP_STD).transpose(2, 0, 1)
    depth = CAMERA_Z - np.nan_to_num(height.astype(np.float32), nan=0.0)
    return np.ascontiguousarray(image), (1.0 - depth / max(float(depth.max()), 1e-5))[None].astype(np.float32)


class AffordanceEpisodes(Dataset):
    """Samples over one or more collected episode folders (see the module docstring)."""

    def __init__(self, roots: list[str | Path], image_size: int = 224, context_length: int = 20, relabel: bool = True,
                 cached_shards: int = 128, lifted_region: bool = False):
        from ..sim.collect import EpisodeDataset

        self.sets = [EpisodeDataset(r) for r in roots]
        self.image_size, self.context_length = image_size, context_length
        self.lifted_region = lifted_region
        self.samples: list[tuple[int, int, str, float]] = []  # (set, episode, text, label)
        for s, ds in enumerate(self.sets):
            for i, meta in enumerate(ds.records):
                self.samples.append((s, i, meta["instruction"], float(meta["lifted_target"])))
                if relabel and meta.get("relabelled"):
                    self.samples.append((s, i, meta["relabelled"], 1.0))
        # Shuffled replay touches shards in random order: keep decoded shards (32 episodes,
        # ~8 MB each) rather than decompressing one per sample.
        self._shards: OrderedDict[tuple[int, str], dict[str, np.ndarray]] = OrderedDict()
        self.cached_shards = cached_shards

    def _episode(self, s: int, i: int) -> dict[str, Any]:
        rec = self.sets[s].records[i]
        key = (s, rec["shard"])
        if key not in self._shards:
            self._shards[key] = self.sets[s]._shard(rec["shard"])  # its reader and its errors
            while len(self._shards) > self.cached_shards:
                self._shards.popitem(last=False)
        self._shards.move_to_end(key)
        arrays = self._shards[key]
        return {**rec, "rgb": arrays["rgb"][rec["slot"]], "height": arrays["height"][rec["slot"]].astype(np.float32),
                "seg": arrays["seg"][rec["slot"]]}

    def __len__(self) -> int:
        return len(self.samples)

    def labels(self) -> np.ndarray:
        return np.array([s[3] for s in self.samples])

    def __getitem__(self, index: int) -> dict[str, Any]:
        s, i, text, label = self.samples[index]
        ep = self._episode(s, i)
        image, depth = heightmap_inputs(ep["rgb"], ep["height"], self.image_size)
        scale = self.image_size / ep["rgb"].shape[0]
        pixel = [min(int(ep["row"] * scale), self.image_size - 1), min(int(ep["col"] * scale), self.image_size - 1)]
        item = {"image": torch.from_numpy(image), "depth": torch.from_numpy(depth),
                "tokens": tokenize(text, self.context_length), "pixel": torch.tensor(pixel, dtype=torch.long),
                "rotation": torch.tensor(int(ep["rotation"]), dtype=torch.long), "label": torch.tensor(label),
                "sentence": text}
        if self.lifted_region:
            # The object a grasp lifted is what vanished from the view (the before / after
            # difference a real robot sees): all of it takes this sample's label at the executed
            # rotation (ours; denser than the executed pixel alone).
            region = np.zeros((self.image_size, self.image_size), bool)
            if ep.get("lifted") is not None:
                lifted = (ep["seg"] == int(ep["lifted"])).astype(np.uint8)
                region = cv2.resize(lifted, (self.image_size,) * 2, interpolation=cv2.INTER_NEAREST) > 0
            item["label_region"] = torch.from_numpy(region)
        return item


def collate(items: list[dict[str, Any]]) -> dict[str, Any]:
    out = {k: torch.stack([it[k] for it in items]) for k in ("image", "depth", "tokens", "pixel", "rotation", "label")}
    if "label_region" in items[0]:
        out["label_region"] = torch.stack([it["label_region"] for it in items])
    out["sentences"] = [it["sentence"] for it in items]
    return out


class EpisodeDataModule(_GroundingDataModule):
    """Replay of collected episodes: a seeded split of the episode folders' samples into train
    and val (val: `val_fraction`); no test split (ETRG-B is tested in the simulator)."""

    collate_fn = staticmethod(collate)

    def __init__(self, episodes: list[str | Path], image_size: int = 224, context_length: int = 20, batch_size: int = 32,
                 eval_batch_size: int = 64, num_workers: int = 0, val_fraction: float = 0.05, seed: int = 0,
                 lifted_region: bool = False):
        super().__init__("train", "val", None, batch_size, eval_batch_size, num_workers, seed, ["val"])
        self.roots = [Path(r) for r in episodes]
        self.image_size, self.context_length, self.val_fraction = image_size, context_length, val_fraction
        self.lifted_region = lifted_region
        self._all: AffordanceEpisodes | None = None

    def make_dataset(self, split: str, train: bool = False) -> Dataset:
        from torch.utils.data import Subset

        if self._all is None:
            self._all = AffordanceEpisodes(self.roots, self.image_size, self.context_length, lifted_region=self.lifted_region)
            order = np.random.default_rng(self.seed).permutation(len(self._all))
            n_val = max(1, int(round(self.val_fraction * len(order)))) if len(order) > 1 else 0
            self._split = {"val": order[:n_val].tolist(), "train": order[n_val:].tolist()}
        if split not in self._split:
            raise ValueError(f"episode replay has splits train and val, not {split!r}")
        return Subset(self._all, self._split[split])
