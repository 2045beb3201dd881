"""LightningDataModules: referring segmentation (refer layout) and OCID-VLG, real or synthetic."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import lightning as L
from torch.utils.data import DataLoader

from .refer import ReferDataset, collate

log = logging.getLogger(__name__)


class ReferringDataModule(L.LightningDataModule):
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
    ):
        super().__init__()
        self.root, self.dataset, self.split_by, self.image_dir = Path(root), dataset, split_by, Path(image_dir)
        self.image_size, self.context_length = image_size, context_length
        self.train_split, self.val_split = train_split, val_split
        self.test_splits = list(test_splits or [val_split])
        self.batch_size, self.eval_batch_size, self.num_workers = batch_size, eval_batch_size, num_workers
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

    def setup(self, stage: str | None = None) -> None:
        if stage in (None, "fit"):
            self.train_set = self.make_dataset(self.train_split, train=True)
            self.val_set = self.make_dataset(self.val_split)
        if stage in (None, "validate") and not hasattr(self, "val_set"):
            self.val_set = self.make_dataset(self.val_split)
        if stage in (None, "test"):
            self.test_sets = {s: self.make_dataset(s) for s in self.test_splits}

    def _loader(self, ds, shuffle: bool, batch_size: int) -> DataLoader:
        return DataLoader(ds, batch_size=batch_size, shuffle=shuffle, num_workers=self.num_workers, collate_fn=collate,
                          persistent_workers=self.num_workers > 0, drop_last=False)

    def train_dataloader(self):
        return self._loader(self.train_set, True, self.batch_size)

    def val_dataloader(self):
        return self._loader(self.val_set, False, self.eval_batch_size)

    def test_dataloader(self):
        return [self._loader(ds, False, self.eval_batch_size) for ds in self.test_sets.values()]


class OCIDVLGDataModule(L.LightningDataModule):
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
    ):
        super().__init__()
        self.root, self.version = Path(root), version
        self.image_size, self.context_length, self.with_depth = image_size, context_length, with_depth
        self.train_split, self.val_split = train_split, val_split
        self.test_splits = list(test_splits or ["test"])
        self.batch_size, self.eval_batch_size, self.num_workers = batch_size, eval_batch_size, num_workers
        self.synthetic = dict(synthetic) if synthetic else None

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
                              with_depth=self.with_depth)

    def setup(self, stage: str | None = None) -> None:
        if stage in (None, "fit"):
            self.train_set = self.make_dataset(self.train_split, train=True)
            self.val_set = self.make_dataset(self.val_split)
        if stage in (None, "validate") and not hasattr(self, "val_set"):
            self.val_set = self.make_dataset(self.val_split)
        if stage in (None, "test"):
            self.test_sets = {s: self.make_dataset(s) for s in self.test_splits}

    def _loader(self, ds, shuffle: bool, batch_size: int) -> DataLoader:
        from .ocid_vlg import collate as ocid_collate

        return DataLoader(ds, batch_size=batch_size, shuffle=shuffle, num_workers=self.num_workers, collate_fn=ocid_collate,
                          persistent_workers=self.num_workers > 0, drop_last=False)

    def train_dataloader(self):
        return self._loader(self.train_set, True, self.batch_size)

    def val_dataloader(self):
        return self._loader(self.val_set, False, self.eval_batch_size)

    def test_dataloader(self):
        return [self._loader(ds, False, self.eval_batch_size) for ds in self.test_sets.values()]
