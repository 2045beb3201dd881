"""The frozen backbones, their adapter, and their parameter counts against the release."""

import warnings

import pytest
import torch

import groundgrasp
from groundgrasp.backbones.frozen_clip import WeightsError, load_clip
from groundgrasp.modules.vl_adapter import AdaptedBackbone

# The release's own counts at 416 px (architecture.md), and ours must be within 2%.
RELEASE_ADAPTER = {"r50": 2_036_352, "r101": 1_905_280, "vitb16": 1_222_464}
RELEASE_TRAINABLE_RES = {"r50": 32_943_233, "r101": 30_583_425, "vitb16": 29_900_609}


def tokens(batch=2, length=17):
    t = torch.randint(1, 49000, (batch, length))
    t[:, -1] = 49407
    t[-1, 6:] = 0
    t[-1, 5] = 49407
    return t


@pytest.mark.slow
@pytest.mark.parametrize("name", ["r50", "r101", "vitb16"])
def test_parameter_counts_match_release(name):
    model = groundgrasp.create_model("res", name)
    s = model.parameter_summary()
    assert abs(s["adapter"] - RELEASE_ADAPTER[name]) / RELEASE_ADAPTER[name] < 0.02
    assert abs(s["trainable"] - RELEASE_TRAINABLE_RES[name]) / RELEASE_TRAINABLE_RES[name] < 0.02
    assert s["depth"] == 0 and s["backbone"] > 100_000_000
    assert s["trainable"] == s["adapter"] + s["decoder"]


@pytest.mark.parametrize("name", ["tiny", "tiny_vit"])
def test_output_shapes_follow_the_contract(name):
    bb = AdaptedBackbone(name, None, image_size=128, context_length=17).eval()
    out = bb(torch.randn(2, 3, 128, 128), tokens())
    shapes = bb.output_shapes()
    for level, shape in zip(out.levels, shapes.levels):
        assert level.shape[1] == shape.channels
        assert level.shape[-1] == 128 // shape.stride
    assert out.words.shape == (2, 17, shapes.word_dim)
    assert out.sentence.shape == (2, shapes.sentence_dim)
    assert out.pad_mask[-1, 6:].all() and not out.pad_mask[0].any()


def test_backbone_stays_frozen_in_train_mode():
    bb = AdaptedBackbone("tiny", None, image_size=128, context_length=17)
    bb.train()
    assert not bb.clip.training and all(not m.training for m in bb.clip.modules())
    assert all(not p.requires_grad for p in bb.clip.parameters())
    assert all(p.requires_grad for p in bb.adapter.parameters())


def test_release_batchnorm_mode_updates_statistics_and_is_persisted():
    bb = AdaptedBackbone("tiny", None, image_size=128, context_length=17, batchnorm="train")
    bb.train()
    before = bb.clip.visual.bn1.running_mean.clone()
    bb(torch.randn(2, 3, 128, 128), tokens())
    assert not torch.equal(before, bb.clip.visual.bn1.running_mean)
    assert "visual.bn1.running_mean" in bb.persistent_backbone_buffers()


def test_vit_position_embeddings_are_trainable_copies():
    bb = AdaptedBackbone("tiny_vit", None, image_size=128, context_length=17)
    assert bb.adapter.visual_position_embedding.shape == (1 + 8 * 8, 192)
    assert bb.adapter.visual_position_embedding.requires_grad
    assert not bb.clip.visual.positional_embedding.requires_grad
    assert bb.adapter.text_position_embedding.shape == (77, 256)


def test_random_init_is_reproducible_and_seeded():
    a, _ = load_clip("tiny", None, 128, 17, random_seed=3)
    b, _ = load_clip("tiny", None, 128, 17, random_seed=3)
    c, _ = load_clip("tiny", None, 128, 17, random_seed=4)
    ka = a.state_dict()
    assert all(torch.equal(v, b.state_dict()[k]) for k, v in ka.items())
    assert not torch.equal(ka["visual.conv1.weight"], c.state_dict()["visual.conv1.weight"])


def test_random_weights_warn_loudly_once(caplog):
    import warnings

    with warnings.catch_warnings(record=True) as seen, caplog.at_level("WARNING"):
        warnings.simplefilter("always")
        load_clip("tiny", None, 128, 17)
    assert len([w for w in seen if "RANDOM weights" in str(w.message)]) == 1
    assert not [r for r in caplog.records if "RANDOM weights" in r.getMessage()]  # not logged a second time


# -- weight files --------------------------------------------------------------------------
def test_local_state_dict_and_safetensors_load_with_sha256(tmp_path):
    from safetensors.torch import save_file

    ref, _ = load_clip("tiny", None, 128, 17, random_seed=7)
    sd = ref.state_dict()
    torch.save(sd, tmp_path / "tiny.pt")
    save_file({k: v.contiguous() for k, v in sd.items()}, str(tmp_path / "tiny.safetensors"))
    for f in ("tiny.pt", "tiny.safetensors"):
        model, ident = load_clip("tiny", str(tmp_path / f), 128, 17)
        assert ident.sha256 is not None and len(ident.sha256) == 64 and ident.weights.endswith(f)
        assert torch.equal(model.state_dict()["visual.conv1.weight"], sd["visual.conv1.weight"])


def test_openai_torchscript_archive_loads(tmp_path):
    """An OpenAI-style TorchScript archive (as ~/.cache/clip keeps) is read through torch.jit."""
    ref, _ = load_clip("tiny", None, 128, 17, random_seed=5)

    class Holder(torch.nn.Module):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return x

    holder = Holder()
    for name, t in ref.state_dict().items():  # rebuild the module tree with the same names
        *path, leaf = name.split(".")
        m = holder
        for part in path:
            if not hasattr(m, part):
                m.add_module(part, Holder())
            m = getattr(m, part)
        m.register_buffer(leaf, t.clone())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.jit.save(torch.jit.script(holder), str(tmp_path / "RN_tiny.pt"))
    model, ident = load_clip("tiny", str(tmp_path / "RN_tiny.pt"), 128, 17)
    assert torch.equal(model.state_dict()["text_projection"], ref.state_dict()["text_projection"])


def test_missing_weight_file_names_it_and_how_to_get_weights(tmp_path):
    with pytest.raises(WeightsError, match=r"does not exist.*~/.cache/clip"):
        load_clip("tiny", str(tmp_path / "nope.pt"), 128, 17)


def test_truncated_weight_file_is_refused(tmp_path):
    ref, _ = load_clip("tiny", None, 128, 17)
    torch.save(ref.state_dict(), tmp_path / "w.pt")
    data = (tmp_path / "w.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(WeightsError, match="truncated"):
        load_clip("tiny", str(tmp_path / "cut.pt"), 128, 17)


def test_weights_of_another_architecture_are_refused(tmp_path):
    other, _ = load_clip("tiny_vit", None, 128, 17)
    torch.save(other.state_dict(), tmp_path / "vit.pt")
    with pytest.raises(WeightsError, match="do not fit backbone=tiny.*looks like a ViT"):
        load_clip("tiny", str(tmp_path / "vit.pt"), 128, 17)


def test_pickle_named_safetensors_is_refused(tmp_path):
    torch.save({"a": torch.zeros(1)}, tmp_path / "w.safetensors")
    with pytest.raises(WeightsError, match="pickle"):
        load_clip("tiny", str(tmp_path / "w.safetensors"), 128, 17)


def test_bad_backbone_name_and_image_size():
    with pytest.raises(ValueError, match="unknown backbone 'r51'.*r50"):
        groundgrasp.create_model("res", "r51")
    with pytest.raises(ValueError, match="cannot be tiled by tiny_vit's 16px patches"):
        AdaptedBackbone("tiny_vit", None, image_size=130)
    with pytest.raises(ValueError, match="unknown task"):
        groundgrasp.create_model("segment", "tiny")


def test_offline_openai_tag_fails_with_what_was_tried(monkeypatch, tmp_path):
    import urllib.error

    import open_clip.pretrained

    import groundgrasp.backbones.frozen_clip as fc

    def offline(cfg, *args, **kwargs):  # what a machine without a network gets, without waiting for its timeout
        raise urllib.error.URLError("[Errno -3] Temporary failure in name resolution")

    monkeypatch.setattr(fc, "OPENAI_CACHE", tmp_path)
    monkeypatch.setattr(open_clip.pretrained, "download_pretrained", offline)
    with pytest.raises(WeightsError, match=r"tried .*RN50.pt.*open_clip download of RN50-quickgelu/openai \(URLError: .*name resolution"):
        fc._resolve_openai(fc.get_backbone_spec("r50"))
