"""The mini CLIP: its pretraining pipeline, the shipped weight file, and bad weight files."""

import json
import shutil

import numpy as np
import pytest
import torch
from conftest import ROOT, compose

from groundgrasp.backbones import frozen_clip
from groundgrasp.backbones.frozen_clip import (
    WeightsError,
    bundled_weight_file,
    load_clip,
    sha256_of,
)
from groundgrasp.pretraining import PretrainConfig, pretrain
from groundgrasp.pretraining.pairs import PRETRAIN_STREAM, render_pretraining_scenes

SMOKE = dict(scenes=8, heldout_scenes=4, steps=2, batch_size=4, warmup_steps=1, workers=1, log_every=1,
             image_sizes=(128, 96))


@pytest.fixture(scope="module")
def smoke_weights(tmp_path_factory):
    """Two pretraining runs of the same seed, and one of another seed."""
    tmp = tmp_path_factory.mktemp("pretrain")
    records = {}
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        records[name] = pretrain(PretrainConfig(seed=seed, **SMOKE), tmp / name / "mini_clip.safetensors", progress=False)
    return tmp, records


def test_pretraining_is_deterministic_from_its_seed(smoke_weights):
    tmp, rec = smoke_weights
    assert rec["a"]["sha256"] == rec["b"]["sha256"]
    assert rec["a"]["sha256"] != rec["c"]["sha256"]
    assert rec["a"]["history"] == rec["b"]["history"]
    assert sha256_of(tmp / "a" / "mini_clip.safetensors") == rec["a"]["sha256"]
    on_disk = json.loads((tmp / "a" / "mini_clip.json").read_text())
    assert on_disk["sha256"] == rec["a"]["sha256"] and on_disk["recipe"]["config"]["seed"] == 0
    assert set(on_disk["zero_shot"]) >= {"colour_accuracy", "colour_chance", "category_accuracy", "referring_accuracy",
                                         "position_accuracy", "position_chance", "position_commonest"}
    assert "position" not in rec["a"]["history"][0], "the position term is off in the shipped recipe"
    assert not list((tmp / "a").glob(".*tmp*")), "temporary files left behind"


def test_the_position_term_is_trained_when_weighted(tmp_path, smoke_weights):
    """pretrain.position_weight > 0 adds the nine-way position term to the loss (logged as
    `position`); it changes the weights, and its zero-shot check scores position too."""
    import math

    rec = pretrain(PretrainConfig(seed=0, position_weight=1.0, **SMOKE), tmp_path / "mini_clip.safetensors", progress=False)
    first = rec["history"][0]
    assert "position" in first and 0 < first["position"] < 2 * math.log(9)
    assert math.isclose(first["loss"], first["caption"] + first["description"] + first["referring"] + first["position"], abs_tol=1e-3)
    assert rec["recipe"]["config"]["position_weight"] == 1.0
    assert rec["sha256"] != smoke_weights[1]["a"]["sha256"], "the same seed without the term gave the same file"
    z = rec["zero_shot"]
    assert z["position_chance"] == pytest.approx(1 / 9) and 1 / 9 <= z["position_commonest"] <= 1 and 0 <= z["position_accuracy"] <= 1


def test_the_relation_term_is_trained_when_weighted(tmp_path, smoke_weights):
    """pretrain.relation_weight > 0 adds the four-way relation term (logged as `relation`); the
    other texts of a batch are drawn as without it, and the zero-shot check scores relations."""
    import math

    rec = pretrain(PretrainConfig(seed=0, relation_weight=0.5, **SMOKE), tmp_path / "mini_clip.safetensors", progress=False)
    first, plain = rec["history"][0], smoke_weights[1]["a"]["history"][0]
    assert "relation" in first and 0 < first["relation"] < 2 * math.log(4)
    assert math.isclose(first["loss"], first["caption"] + first["description"] + first["referring"] + 0.5 * first["relation"],
                        abs_tol=1e-3)
    # step 0 runs on the same weights: the same texts give the same contrastive terms
    assert all(first[k] == plain[k] for k in ("caption", "description", "referring"))
    assert rec["sha256"] != smoke_weights[1]["a"]["sha256"]
    z = rec["zero_shot"]
    assert z["relation_chance"] == 0.25 and z["relation_pairs"] > 0 and 0 <= z["relation_accuracy"] <= 1
    assert 0.25 <= z["relation_commonest"] <= 1


def test_relation_pairs_follow_the_relation_template():
    """The pairs are those the downstream template can name: a landmark unique by category, of
    another category, one relation holding; the four sentences differ only in the relation."""
    from groundgrasp.pretraining.pairs import PretrainScene, relation_pairs, relation_texts
    from groundgrasp.sim.language import Referent

    def ref(i, name, x, y):
        return Referent(i, name, "red", "round", (x, y), "middle")

    # mug 0 left of the bowl, mug 1 behind it (y smaller is farther), a banana within 12 px of the bowl
    refs = [ref(0, "mug", 20, 100), ref(1, "mug", 100, 20), ref(2, "bowl", 100, 100), ref(3, "banana", 105, 104)]
    scene = PretrainScene(0, "res", np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4), np.uint8), refs)
    pairs = relation_pairs(scene, {1, 2, 3, 4})
    assert (0, 2, 0) in pairs and (1, 2, 2) in pairs and (2, 0, 1) not in pairs  # no mug is a landmark: there are two
    assert not [p for p in pairs if p[:2] == (3, 2)]  # banana and bowl within 12 px: no relation
    assert (0, 3, 0) in pairs and (2, 3, 0) not in pairs  # banana is unique; bowl-banana within 12 px: no relation
    assert relation_pairs(scene, {1, 2, 4}) == [p for p in pairs if 2 not in p[:2]]  # the bowl not visible
    assert relation_texts(scene, 0, 2) == ["the mug to the left of the bowl", "the mug to the right of the bowl",
                                           "the mug behind the bowl", "the mug in front of the bowl"]


def test_pretrained_file_loads_as_backbone_weights(smoke_weights):
    tmp, rec = smoke_weights
    path = tmp / "a" / "mini_clip.safetensors"
    clip, ident = load_clip("mini", str(path), 224, 17)
    assert ident.sha256 == rec["a"]["sha256"] and ident.weights == str(path.resolve())
    from safetensors.torch import load_file

    saved = load_file(str(path))
    own = clip.state_dict()
    assert all(torch.equal(own[k], v.to(own[k].dtype)) for k, v in saved.items())


def test_pretraining_scenes_are_not_downstream_scenes():
    """Pretraining scenes draw from a three-number seed sequence, the datasets from [seed, index]:
    the same (seed, index) gives another scene."""
    pre = render_pretraining_scenes(0, 0, 3, workers=1, progress=False)
    from groundgrasp.data.generation import render_visible_scene
    from groundgrasp.sim.scene import Camera

    for s in pre:
        res = render_visible_scene(0, s.index, 4, 7, Camera(320, 240), 60)
        assert res is None or [(o.item.name, o.colour) for o in res.objects] != [(r.name, r.colour) for r in s.referents]
    assert np.random.default_rng([PRETRAIN_STREAM, 0, 0]).integers(1 << 30) != np.random.default_rng([0, 0]).integers(1 << 30)


def test_interrupted_pretraining_leaves_no_weight_file(tmp_path, monkeypatch):
    out = tmp_path / "mini_clip.safetensors"
    import safetensors.torch

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(safetensors.torch, "save_file", boom)
    with pytest.raises(KeyboardInterrupt):
        frozen_clip.write_weight_file({"w": torch.zeros(2)}, out, {"arch": "mini"})
    assert not out.exists() and not list(tmp_path.iterdir())


def test_bundled_weights_ship_with_their_record():
    path = bundled_weight_file("mini")
    assert path.is_file(), "the shipped mini CLIP is missing"
    assert path.stat().st_size <= 25 * 2**20
    record = json.loads(path.with_suffix(".json").read_text())
    assert record["sha256"] == sha256_of(path)
    assert record["recipe"]["command"].startswith("python src/pretrain.py")
    z = record["zero_shot"]
    assert z["colour_accuracy"] > 3 * z["colour_chance"] and z["category_accuracy"] > 3 * z["category_chance"]
    clip, ident = load_clip("mini", "bundled", 224, 17)
    assert ident.weights == "bundled" and ident.sha256 == record["sha256"]


def _copy_bundled(tmp_path):
    src = bundled_weight_file("mini")
    dst = tmp_path / src.name
    shutil.copy(src, dst)
    shutil.copy(src.with_suffix(".json"), dst.with_suffix(".json"))
    return dst


def test_missing_bundled_file_says_how_to_rebuild(tmp_path, monkeypatch):
    monkeypatch.setattr(frozen_clip, "BUNDLED_DIR", tmp_path / "nowhere")
    with pytest.raises(WeightsError, match=r"missing: looked for .*mini_clip.safetensors.*src/pretrain.py"):
        load_clip("mini", "bundled", 224, 17)


def test_truncated_weight_file_is_refused(tmp_path):
    path = _copy_bundled(tmp_path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(WeightsError, match=r"(truncated|does not match its record).*src/pretrain.py"):
        load_clip("mini", str(path), 224, 17)


def test_weight_file_disagreeing_with_its_record_is_refused(tmp_path):
    path = _copy_bundled(tmp_path)
    rec = json.loads(path.with_suffix(".json").read_text())
    rec["sha256"] = "0" * 64
    path.with_suffix(".json").write_text(json.dumps(rec))
    with pytest.raises(WeightsError, match="does not match its record"):
        load_clip("mini", str(path), 224, 17)
    path.with_suffix(".json").unlink()
    with pytest.raises(WeightsError, match="has no record"):
        load_clip("mini", str(path), 224, 17)


def test_record_of_other_settings_is_refused(tmp_path):
    path = _copy_bundled(tmp_path)
    rec = json.loads(path.with_suffix(".json").read_text())
    rec["open_clip_config"]["text_cfg"]["width"] = 128
    path.with_suffix(".json").write_text(json.dumps(rec))
    with pytest.raises(WeightsError, match="another mini architecture"):
        load_clip("mini", str(path), 224, 17)


def test_foreign_weight_files_are_refused(tmp_path):
    from safetensors.torch import save_file

    plain = tmp_path / "plain.safetensors"  # an open_clip-style state dict, not made by src/pretrain.py
    clip, _ = load_clip("mini", None, 224, 17)
    save_file({k: v.contiguous() for k, v in clip.state_dict().items()}, str(plain))
    with pytest.raises(WeightsError, match="not a CLIP pretrained by groundgrasp"):
        load_clip("mini", str(plain), 224, 17)
    pt = tmp_path / "mini.pt"
    torch.save(clip.state_dict(), pt)
    with pytest.raises(WeightsError, match="not a safetensors file written by src/pretrain.py"):
        load_clip("mini", str(pt), 224, 17)
    with pytest.raises(WeightsError, match="no bundled weights"):
        load_clip("tiny", "bundled", 224, 17)
    # the mini file offered to another architecture
    with pytest.raises(WeightsError, match="holds a pretrained 'mini' CLIP, not backbone=tiny"):
        load_clip("tiny", str(bundled_weight_file("mini")), 224, 17)


def test_artifact_refuses_other_mini_weights(smoke_weights, tmp_path):
    import groundgrasp
    from groundgrasp.hub.artifact import ArtifactError

    model = groundgrasp.create_model("res", "mini", weights="bundled", image_size=128, dim=64, decoder_ffn_dim=64)
    model.save_pretrained(tmp_path / "art")
    cfg = json.loads((tmp_path / "art" / "adapter_config.json").read_text())
    assert cfg["backbone_identity"]["sha256"] == sha256_of(bundled_weight_file("mini"))
    groundgrasp.from_pretrained(tmp_path / "art")  # "auto": the bundled CLIP it was trained on
    other = smoke_weights[0] / "a" / "mini_clip.safetensors"
    with pytest.raises(ArtifactError, match="trained on the mini CLIP with sha256"):
        groundgrasp.from_pretrained(tmp_path / "art", weights=str(other))


def test_pretrain_entry_point_composes():
    cfg = compose(["pretrain=smoke"], config_name="pretrain")
    c = PretrainConfig.from_dict(dict(cfg.pretrain))
    assert c.steps == 3 and c.arch == "mini"
    full = PretrainConfig.from_dict(dict(compose([], config_name="pretrain").pretrain))
    shipped = json.loads(bundled_weight_file("mini").with_suffix(".json").read_text())["recipe"]["config"]
    # bf16=auto is the shipped file's bf16=true on a CPU with bf16 arithmetic, where it was made
    # (1.5 s a step; emulated bf16 takes 12x that), and fp32 elsewhere
    assert full.bf16 == "auto" and shipped["bf16"] is True
    # the shipped file was pretrained with the position and relation terms
    assert shipped["position_weight"] == full.position_weight == 1.0
    assert shipped["relation_weight"] == full.relation_weight == 1.0
    assert {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(full).items()} == {**shipped, "bf16": "auto"}, \
        "conf/pretrain/mini.yaml is no longer the shipped file's recipe"
    with pytest.raises(ValueError, match="unknown pretraining option"):
        PretrainConfig.from_dict({"stepz": 3})
    assert (ROOT / "src" / "pretrain.py").is_file()


def test_pretrain_bf16_auto_follows_the_cpu(monkeypatch, caplog):
    from groundgrasp.pretraining import loop
    from groundgrasp.training import run

    monkeypatch.setattr(run, "cpu_has_bf16", lambda: False)
    assert loop.resolve_bf16("auto") is False
    assert loop.resolve_bf16(False) is False
    with caplog.at_level("WARNING"):
        assert loop.resolve_bf16(True) is True  # as asked, but said to be emulated
    assert "emulated" in caplog.text
    monkeypatch.setattr(run, "cpu_has_bf16", lambda: True)
    assert loop.resolve_bf16("auto") is True
    assert PretrainConfig.from_dict({"bf16": "auto"}).bf16 == "auto"
    with pytest.raises(ValueError, match="pretrain.bf16='yes'"):
        PretrainConfig.from_dict({"bf16": "yes"})
