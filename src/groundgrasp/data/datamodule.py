"""LightningDataModules: referring segmentation (refer layout) and OCID-VLG, real or synthetic.

Sampling is made resumable and distribution-safe here rather than left to defaults:
- training shuffles with a DistributedSampler seeded by the run's seed and re-seeded per epoch
  (Lightning calls `set_epoch`), on one process as on many, so a run resumed at an epoch boundary
  sees the same order as an uninterrupted one;
- evaluation shards the data across processes without padding (torch's DistributedSampler
  repeats samples to even out ranks, which would count them twice), so the metrics of a DDP run,
  summed through torchmetrics states, equal the single-process ones.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import lightning as L
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from .refer import ReferDataset
from .refer import collate as refer_collate

log = logging.getLogger(__name__)


def _world() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_world_size(), dist.get_rank()
    return 1, 0


class UnpaddedShardSampler(DistributedSampler):
    """Rank r of W gets samples r, r+W, r+2W, ...: every sample exactly once over all ranks.

    A DistributedSampler subclass so that Lightning keeps it instead of injecting its own."""

    def __init__(self, dataset: Dataset, num_replicas: int, rank: int):
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=False, drop_last=False)
        self.num_samples = len(range(rank, len(dataset), num_replicas))  # type: ignore[arg-type]
        self.total_size = len(dataset)  # type: ignore[arg-type]

    def __iter__(self) -> Iterator[int]:
        return iter(range(self.rank, self.total_size, self.num_replicas))


class _GroundingDataModule(L.LightningDataModule):
    """What both datamodules share: splits, loaders, samplers. Subclasses make the datasets."""

    collate_fn: Callable[[list[dict[str, Any]]], dict[str, Any]]

    def __init__(self, train_split: str, val_split: str, test_splits: list[str] | None, batch_size: int,
                 eval_batch_size: int, num_workers: int, seed: int, default_test_splits: list[str]):
        super().__init__()
        self.train_split, self.val_split = train_split, val_split
        self.test_splits = list(test_splits or default_test_splits)
        self.batch_size, self.eval_batch_size, self.num_workers = batch_size, eval_batch_size, num_workers
        self.seed = seed

    def make_dataset(self, split: str, train: bool = False) -> Dataset:
        raise NotImplementedError

    def setup(self, stage: str | None = None) -> None:
        if stage in (None, "fit"):
            self.train_set = self.make_dataset(self.train_split, train=True)
            self.val_set = self.make_dataset(self.val_split)
        if stage in (None, "validate") and not hasattr(self, "val_set"):
            self.val_set = self.make_dataset(self.val_split)
        if stage in (None, "test"):
            self.test_sets = {s: self.make_dataset(s) for s in self.test_splits}

    def _loader(self, ds: Dataset, train: bool, batch_size: int) -> DataLoader:
        world, rank = _world()
        if train:
            sampler = DistributedSampler(ds, num_replicas=world, rank=rank, shuffle=True, seed=self.seed, drop_last=False)
        else:
            sampler = UnpaddedShardSampler(ds, world, rank)
        return DataLoader(ds, batch_size=batch_size, sampler=sampler, num_workers=self.num_workers,
                          collate_fn=type(self).collate_fn, persistent_workers=self.num_workers > 0, drop_last=False)

    def train_dataloader(self):
        return self._loader(self.train_set, True, self.batch_size)

    def val_dataloader(self):
        return self._loader(self.val_set, False, self.eval_batch_size)

    def test_dataloader(self):
        return [self._loader(ds, False, self.eval_batch_size) for ds in self.test_sets.values()]


class ReferringDataModule(_GroundingDataModule):
    collate_fn = staticmethod(refer_collate)

    def __init__(
        self,
        root: str,
        dataset: str,
        split_by: str,
        image_dir: str,
        image_size: int = 416,
        context_length: int = 17,
        train_split: str = "train",
        val_split: str = "val",
        test_splits: list[str] | None = None,
        batch_size: int = 16,
        eval_batch_size: int = 16,
        num_workers: int = 0,
        synthetic: dict[str, Any] | None = None,
        seed: int = 0,
    ):
        super().__init__(train_split, val_split, test_splits, batch_size, eval_batch_size, num_workers, seed, [val_split])
        self.root, self.dataset, self.split_by, self.image_dir = Path(root), dataset, split_by, Path(image_dir)
        self.image_size, self.context_length = image_size, context_length
        self.synthetic = dict(synthetic) if synthetic else None
        self.allowed_splits = ("train", "val", "testA", "testB") if self.synthetic else None

    def prepare_data(self) -> None:
        if not self.synthetic:
            return
        from .synthetic_res import check_cached_settings, generate_synthetic_refer

        if (self.root / self.dataset / f"refs({self.split_by}).p").is_file():
            check_cached_settings(self.root, **self.synthetic)
        else:
            log.info("generating the synthetic RES dataset under %s", self.root)
            generate_synthetic_refer(self.root, dataset=self.dataset, **self.synthetic)

    def make_dataset(self, split: str, train: bool = False) -> ReferDataset:
        return ReferDataset(
            self.root, self.dataset, self.split_by, split, self.image_dir, self.image_size, self.context_length,
            train=train, allowed_splits=self.allowed_splits,
        )


class OCIDVLGDataModule(_GroundingDataModule):
    """OCID-VLG (one of its four versions) from its released layout; with `synthetic` settings
    the synthetic stand-in is generated under `root` on first use."""

    def __init__(
        self,
        root: str,
        version: str = "multiple",
        image_size: int = 416,
        context_length: int = 20,
        train_split: str = "train",
        val_split: str = "val",
        test_splits: list[str] | None = None,
        batch_size: int = 10,
        eval_batch_size: int = 16,
        num_workers: int = 0,
        with_depth: bool = True,
        synthetic: dict[str, Any] | None = None,
        seed: int = 0,
        decode_cache_mb: float = 0,
    ):
        super().__init__(train_split, val_split, test_splits, batch_size, eval_batch_size, num_workers, seed, ["test"])
        self.decode_cache_mb = decode_cache_mb
        self.root, self.version = Path(root), version
        self.image_size, self.context_length, self.with_depth = image_size, context_length, with_depth
        self.synthetic = dict(synthetic) if synthetic else None

    @staticmethod
    def collate_fn(items):
        from .ocid_vlg import collate

        return collate(items)

    def prepare_data(self) -> None:
        if not self.synthetic:
            return
        from .synthetic_ocid import check_cached_settings, generate_synthetic_ocid_vlg

        if (self.root / "refer" / "multiple" / "test_expressions.json").is_file():
            check_cached_settings(self.root, **self.synthetic)
        else:
            log.info("generating the synthetic OCID-VLG dataset under %s", self.root)
            generate_synthetic_ocid_vlg(self.root, **self.synthetic)

    def make_dataset(self, split: str, train: bool = False):
        from .ocid_vlg import OCIDVLGDataset

        return OCIDVLGDataset(self.root, self.version, split, self.image_size, self.context_length, train=train,
                              with_depth=self.with_depth, decode_cache_mb=self.decode_cache_mb if train else 0)
