"""frame_cache_mb: the frozen CLIP's sentence-independent image features kept per image give the
same numbers as computing them again, within a memory budget, and are refused where they would
go stale."""

import pytest
import torch
from conftest import compose, tiny_rgs_overrides, tiny_train_overrides

from groundgrasp.training.frame_cache import ImageFeatureCache
from groundgrasp.training.run import build_module, train


def encode_counting(calls: list[int]):
    def encode(images):
        calls.append(images.shape[0])
        return images.flatten(1) * 2.0

    return encode


def test_cache_reuses_features_in_batch_order_and_counts():
    calls: list[int] = []
    cache = ImageFeatureCache(max_bytes=2**20)
    images = torch.arange(4 * 3, dtype=torch.float32).reshape(4, 3, 1, 1)
    first = cache.features(["a", "b", "c", "d"], images, encode_counting(calls))
    assert torch.equal(first, images.flatten(1) * 2.0) and calls == [4]
    # a mixed batch: two seen (reordered), one new; only the new image is encoded
    mixed = torch.stack([images[2], torch.full((3, 1, 1), 7.0), images[0]])
    out = cache.features(["c", "e", "a"], mixed, encode_counting(calls))
    assert calls == [4, 1]
    assert torch.equal(out, mixed.flatten(1) * 2.0)
    assert (cache.hits, cache.misses, len(cache)) == (2, 5, 5)


def test_cache_stops_adding_at_its_budget_and_still_answers():
    calls: list[int] = []
    row_bytes = 3 * 4  # three float32 features per image
    cache = ImageFeatureCache(max_bytes=2 * row_bytes)
    images = torch.randn(3, 3, 1, 1)
    cache.features(["a", "b", "c"], images, encode_counting(calls))
    assert len(cache) == 2 and cache.bytes == 2 * row_bytes
    again = cache.features(["a", "b", "c"], images, encode_counting(calls))
    assert calls == [3, 1]  # "c" did not fit: computed again, correctly
    assert torch.equal(again, images.flatten(1) * 2.0)
    assert "2 images" in cache.summary()


def test_same_image_twice_in_one_batch_is_stored_once():
    cache = ImageFeatureCache(max_bytes=2**20)
    images = torch.ones(2, 3, 1, 1)
    cache.features(["a", "a"], images, encode_counting([]))
    assert len(cache) == 1 and cache.bytes == 12


def _run(overrides, tmp, cache_mb):
    metrics, objects = train(compose([*overrides, f"frame_cache_mb={cache_mb}"], output_dir=tmp))
    model = objects["module"].model
    return metrics, {k: v.clone() for k, v in model.trainable_state_dict().items()}, objects["module"].frame_cache


@pytest.mark.parametrize("task", ["res", "rgs"])
def test_cached_training_matches_uncached_exactly(task, synthetic_root, synthetic_ocid_root, tmp_path):
    # two epochs over the same few batches: the second reuses the first's features, and
    # validation and test reuse them again
    make = tiny_train_overrides if task == "res" else tiny_rgs_overrides
    root = synthetic_root if task == "res" else synthetic_ocid_root
    overrides = [o for o in make(root, tmp_path) if not o.startswith("trainer.max_epochs")]
    overrides += ["trainer.max_epochs=2", "seed=3", "channels_last=true"]
    plain_metrics, plain_state, none = _run(overrides, tmp_path / "plain", 0)
    cached_metrics, cached_state, cache = _run(overrides, tmp_path / "cached", 64)
    assert none is None and cache is not None and cache.hits > 0
    assert plain_state.keys() == cached_state.keys()
    for k in plain_state:
        assert torch.equal(plain_state[k], cached_state[k]), k
    assert plain_metrics == cached_metrics


@pytest.mark.parametrize("override, named", [
    ("backbone.finetune=true", "backbone.finetune=true trains the CLIP"),
    ("backbone.batchnorm=train", "backbone.batchnorm=train"),
])
def test_cache_is_off_with_a_warning_where_the_features_would_change(override, named, synthetic_root, tmp_path):
    overrides = [*tiny_train_overrides(synthetic_root, tmp_path), "frame_cache_mb=64", override]
    with pytest.warns(UserWarning, match=f"frame_cache_mb=64 is off: {named}"):
        module = build_module(compose(overrides))
    assert module.frame_cache is None


def test_cache_is_off_for_simulator_frames_and_refuses_a_negative_budget(synthetic_root, tmp_path):
    with pytest.warns(UserWarning, match="task=rga"):
        assert build_module(compose(["task=rga", "backbone=tiny", "frame_cache_mb=64", f"paths.log_dir={tmp_path}"])).frame_cache is None
    with pytest.raises(ValueError, match="frame_cache_mb must be >= 0"):
        build_module(compose([*tiny_train_overrides(synthetic_root, tmp_path), "frame_cache_mb=-1"]))


def test_quickstart_with_the_clip_trainable_still_composes_and_builds():
    # README's upper bound, `experiment=quickstart variant=full`: the cache steps aside
    cfg = compose(["experiment=quickstart", "variant=full", "backbone.weights=null"])
    assert cfg.frame_cache_mb > 0
    with pytest.warns(UserWarning, match="finetune"):
        assert build_module(cfg).frame_cache is None
