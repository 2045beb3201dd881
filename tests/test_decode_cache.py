"""data.decode_cache_mb: OCID-VLG training frames kept decoded and letterboxed after their first read."""

import numpy as np
import pytest
import torch

from groundgrasp.data.letterbox import letterbox_mask
from groundgrasp.data.ocid_vlg import OCIDVLGDataset, instance_mask, letterbox_instances
from groundgrasp.data.refer import DatasetError


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("shape", [(480, 640), (37, 91), (200, 150), (91, 37)])
def test_letterboxed_ids_give_the_letterboxed_mask(dtype, shape):
    rng = np.random.default_rng(0)
    ids = rng.integers(0, 6, size=shape).astype(dtype) * (300 if dtype == np.uint16 else 1)
    boxed = letterbox_instances(ids, 160)
    assert boxed.dtype == dtype
    for i in np.unique(ids):  # 0 too: the padding is not the background
        assert np.array_equal(instance_mask(boxed, int(i), shape), letterbox_mask(ids == i, 160).astype(bool)), i


def _items_equal(a, b):
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], torch.Tensor):
            assert a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]), k
        else:
            assert a[k] == b[k], k


@pytest.mark.parametrize("with_depth", [True, False])
def test_cached_items_equal_read_items(synthetic_ocid_root, with_depth):
    read = OCIDVLGDataset(synthetic_ocid_root, "multiple", "train", image_size=96, train=True, with_depth=with_depth)
    cached = OCIDVLGDataset(synthetic_ocid_root, "multiple", "train", image_size=96, train=True, with_depth=with_depth,
                            decode_cache_mb=64)
    assert len(read._frames) == 0 and read.decode_cache_bytes == 0
    for _ in range(2):  # the first pass fills the cache, the second reads from it
        for i in range(len(read)):
            _items_equal(cached[i], read[i])
    frames = {str(read.paths(i)["rgb"]) for i in range(len(read))}
    assert set(cached._frames) == frames and len(read._frames) == 0
    cached[0]["image"].add_(1.0)  # an item is a copy: the cached frame is untouched
    _items_equal(cached[0], read[0])


def test_budget_and_bad_values(synthetic_ocid_root):
    one = OCIDVLGDataset(synthetic_ocid_root, "multiple", "train", image_size=96, train=True)._read_frame(0, "x")[0].nbytes
    ds = OCIDVLGDataset(synthetic_ocid_root, "multiple", "train", image_size=96, train=True, decode_cache_mb=2.5 * one / 2**20)
    for i in range(len(ds)):
        ds[i]
    assert len(ds._frames) == 2 and ds._frames_bytes <= ds.decode_cache_bytes  # stops adding when full
    evaluation = OCIDVLGDataset(synthetic_ocid_root, "multiple", "test", image_size=96, decode_cache_mb=64)
    evaluation[0]
    assert evaluation.decode_cache_bytes == 0 and not evaluation._frames  # evaluation reads the full-size mask
    with pytest.raises(DatasetError, match="data.decode_cache_mb must be >= 0"):
        OCIDVLGDataset(synthetic_ocid_root, "multiple", "train", train=True, decode_cache_mb=-1)


def test_a_missing_referred_id_is_named_with_the_cache(synthetic_ocid_root):
    ds = OCIDVLGDataset(synthetic_ocid_root, "multiple", "train", image_size=96, train=True, decode_cache_mb=64)
    ds[0]
    ds.samples[0] = {**ds.samples[0], "answer": 250}
    with pytest.raises(DatasetError, match=r"train sample 0 .*no pixel with the referred id 250"):
        ds[0]
