"""Artifacts (save_pretrained / from_pretrained / export / push), several adapters on one CLIP,
predictions from Python and the command line, and the bad inputs they must refuse."""

import json
import os
import pickle
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch
from conftest import ROOT, compose, perturbed, tiny_train_overrides

import groundgrasp
from groundgrasp import AdapterSet, create_model, from_pretrained
from groundgrasp.hub.artifact import CONFIG_NAME, WEIGHTS_NAME, ArtifactError, push_to_hub
from groundgrasp.inference import InputError

TINY = {"image_size": 128, "dim": 64, "decoder_ffn_dim": 64}




@pytest.fixture(scope="module")
def etog():
    return perturbed(create_model("res", "tiny", **TINY))


@pytest.fixture(scope="module")
def etrg():
    return perturbed(create_model("rgs", "tiny", depth_weights=None, **TINY))


def _inputs(n=2, size=128, ctx=17, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, 3, size, size, generator=g), torch.randint(1, 400, (n, ctx), generator=g), torch.rand(n, 1, size, size, generator=g)


def test_artifact_round_trip_holds_only_trainable_tensors(etog, etrg, tmp_path):
    from safetensors import safe_open

    for model, ctx in ((etog, 17), (etrg, 20)):
        folder = model.save_pretrained(tmp_path / model.task, metrics={"val": {"mIoU": 0.5}})
        assert sorted(os.listdir(folder)) == ["README.md", CONFIG_NAME, WEIGHTS_NAME]
        with safe_open(str(folder / WEIGHTS_NAME), framework="pt") as f:
            keys = set(f.keys())
        assert not [k for k in keys if k.startswith("backbone.clip.")]
        assert keys == set(model.trainable_state_dict())
        config = json.loads((folder / CONFIG_NAME).read_text())
        assert config["task"] == model.task and config["backbone_identity"]["arch"] == "tiny"
        assert config["metrics"] == {"val": {"mIoU": 0.5}} and config["groundgrasp_version"] == groundgrasp.__version__
        assert "mIoU" in (folder / "README.md").read_text()
        loaded = from_pretrained(folder)
        x, t, d = _inputs(ctx=ctx)
        with torch.no_grad():
            a, b = model(x, t, d), loaded(x, t, d)
        assert torch.equal(a.logits, b.logits)
        if model.task == "rgs":
            assert torch.equal(a.grasp, b.grasp)


@pytest.mark.parametrize("umask", [0o022, 0o077])
def test_artifact_gets_the_permissions_of_a_shared_file(etog, tmp_path, umask):
    import stat

    old = os.umask(umask)
    try:
        folder = etog.save_pretrained(tmp_path / f"a{umask:o}")
    finally:
        os.umask(old)
    assert stat.S_IMODE(folder.stat().st_mode) == 0o777 & ~umask  # not mkdtemp's 0700
    for f in folder.iterdir():
        assert stat.S_IMODE(f.stat().st_mode) == 0o666 & ~umask, f.name


def test_bf16_artifact_is_half_the_size_and_close(etrg, tmp_path):
    full = etrg.save_pretrained(tmp_path / "fp32")
    half = etrg.save_pretrained(tmp_path / "bf16", dtype="bfloat16")
    s32, s16 = (full / WEIGHTS_NAME).stat().st_size, (half / WEIGHTS_NAME).stat().st_size
    assert 0.45 < s16 / s32 < 0.55
    x, t, d = _inputs(ctx=20)
    with torch.no_grad():
        a, b = etrg(x, t, d), from_pretrained(half)(x, t, d)
    assert (torch.sigmoid(a.logits) - torch.sigmoid(b.logits)).abs().max() < 0.05
    assert not torch.equal(a.logits, b.logits)  # it really stored bf16


def test_trained_checkpoint_exports_and_reloads_in_a_fresh_process(synthetic_root, tmp_path):
    """Train a few steps, export the Lightning checkpoint with the command, load the artifact in
    another process: identical outputs; the artifact is a fraction of a full-model checkpoint."""
    from groundgrasp.hub.loading import load_model
    from groundgrasp.training.run import train

    cfg = compose(tiny_train_overrides(synthetic_root, tmp_path), output_dir=tmp_path / "run")
    _, objects = train(cfg)
    ckpt = objects["output_dir"] / "checkpoints" / "last.ckpt"
    out = tmp_path / "artifact"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    subprocess.run([sys.executable, "-m", "groundgrasp.hub", "export", str(ckpt), str(out)], check=True, env=env, cwd=ROOT)
    config = json.loads((out / CONFIG_NAME).read_text())
    assert "testA" in config["metrics"] and "mIoU" in config["metrics"]["testA"]  # the run's test metrics
    x, t, _ = _inputs(ctx=17)
    torch.save({"x": x, "t": t}, tmp_path / "inputs.pt")
    script = (
        "import torch, groundgrasp; m = groundgrasp.from_pretrained({!r}); i = torch.load({!r});\n"
        "with torch.no_grad(): torch.save(m(i['x'], i['t']).logits, {!r})"
    ).format(str(out), str(tmp_path / "inputs.pt"), str(tmp_path / "out.pt"))
    subprocess.run([sys.executable, "-c", script], check=True, env=env)
    reference = load_model(ckpt)  # the checkpoint itself, loaded here
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the other process: bitwise equality needs the same reduction order
    try:
        with torch.no_grad():
            expected = reference(x, t).logits
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(torch.load(tmp_path / "out.pt"), expected)
    full = tmp_path / "full_model.pt"
    torch.save(reference.state_dict(), full)
    ratio = (out / WEIGHTS_NAME).stat().st_size / full.stat().st_size
    print(f"artifact {(out / WEIGHTS_NAME).stat().st_size} B vs full model {full.stat().st_size} B (ratio {ratio:.3f})")
    assert ratio < 0.5


def test_bad_artifacts_are_refused_with_the_file_named(etog, tmp_path):
    good = etog.save_pretrained(tmp_path / "good")

    def variant(name, edit):
        d = tmp_path / name
        subprocess.run(["cp", "-r", str(good), str(d)], check=True)
        edit(d)
        return d

    no_config = variant("no_config", lambda d: (d / CONFIG_NAME).unlink())
    with pytest.raises(ArtifactError, match=f"missing {CONFIG_NAME}"):
        from_pretrained(no_config)
    no_weights = variant("no_weights", lambda d: (d / WEIGHTS_NAME).unlink())
    with pytest.raises(ArtifactError, match=f"missing {WEIGHTS_NAME}"):
        from_pretrained(no_weights)

    def newer(d):
        c = json.loads((d / CONFIG_NAME).read_text())
        c["format_version"] = 99
        (d / CONFIG_NAME).write_text(json.dumps(c))

    with pytest.raises(ArtifactError, match="format_version 99"):
        from_pretrained(variant("newer", newer))

    def decoding(value):
        def edit(d):
            c = json.loads((d / CONFIG_NAME).read_text())
            c["decoding"] = value
            (d / CONFIG_NAME).write_text(json.dumps(c))
        return edit

    for name, value, match in (("decoding_str", {"grasps_on_predicted_mask": "yes"}, "'grasps_on_predicted_mask'='yes'"),
                               ("decoding_key", {"grasps_on_gt_mask": True}, "'grasps_on_gt_mask'"),
                               ("decoding_list", [True], "must be an object")):
        with pytest.raises(ArtifactError, match=f"{CONFIG_NAME}: 'decoding'.*{match}"):
            from_pretrained(variant(name, decoding(value)))

    def reshaped(d):
        from safetensors.torch import load_file, save_file

        t = load_file(str(d / WEIGHTS_NAME))
        k = next(k for k in t if k.endswith("weight") and t[k].ndim == 2)
        t[k] = torch.zeros(t[k].shape[0] + 1, t[k].shape[1])
        save_file(t, str(d / WEIGHTS_NAME))

    with pytest.raises(ArtifactError, match="wrong shape"):
        from_pretrained(variant("reshaped", reshaped))

    def extra(d):
        from safetensors.torch import load_file, save_file

        t = load_file(str(d / WEIGHTS_NAME))
        t["backbone.clip.visual.conv1.weight"] = torch.zeros(1)  # a frozen CLIP tensor smuggled in
        t.pop(next(iter(k for k in t if k.startswith("decoder."))))
        save_file(t, str(d / WEIGHTS_NAME))

    with pytest.raises(ArtifactError, match=r"1 missing tensors.*1 unexpected tensors.*visual\.conv1"):
        from_pretrained(variant("extra", extra))
    with pytest.raises(ArtifactError, match="for backbone 'tiny', not 'r50'"):
        from_pretrained(good, backbone="r50")
    # pickles: offered as the artifact itself, or hiding behind the safetensors name
    pth = tmp_path / "model.pth"
    torch.save(etog.state_dict(), pth)
    with pytest.raises(ArtifactError, match="pickle.*never unpickle"):
        from_pretrained(pth)

    def pickled(d):
        with open(d / WEIGHTS_NAME, "wb") as f:
            pickle.dump({"x": 1}, f)

    with pytest.raises(ArtifactError, match="pickle"):
        from_pretrained(variant("pickled", pickled))
    with pytest.raises(ArtifactError, match="does not exist"):
        from_pretrained(tmp_path / "nowhere")


def test_failed_save_keeps_the_previous_artifact(etog, tmp_path, monkeypatch):
    folder = etog.save_pretrained(tmp_path / "a")
    before = (folder / WEIGHTS_NAME).read_bytes()
    import safetensors.torch

    def broken(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(safetensors.torch, "save_file", broken)
    with pytest.raises(OSError, match="disk full"):
        etog.save_pretrained(folder)
    assert (folder / WEIGHTS_NAME).read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a"]  # no staging folder left behind


def test_push_to_hub_uploads_the_three_files(etog, tmp_path, monkeypatch):
    import huggingface_hub

    calls = {}

    class FakeApi:
        def __init__(self, token=None):
            calls["token"] = token

        def create_repo(self, repo_id, private=False, exist_ok=False):
            calls["repo"] = (repo_id, private, exist_ok)

        def upload_folder(self, repo_id, folder_path, commit_message, allow_patterns):
            calls["files"] = sorted(os.listdir(folder_path))
            calls["patterns"] = allow_patterns
            from_pretrained(folder_path)  # what is uploaded loads
            return "https://huggingface.co/user/x/commit/abc"

    monkeypatch.setattr(huggingface_hub, "HfApi", FakeApi)
    assert push_to_hub(etog, "user/x", token="t").endswith("abc")
    assert calls["repo"] == ("user/x", False, True) and calls["files"] == ["README.md", CONFIG_NAME, WEIGHTS_NAME]
    broken = tmp_path / "broken"
    broken.mkdir()
    with pytest.raises(ArtifactError):
        push_to_hub(broken, "user/y")


def test_adapters_share_one_frozen_clip(etog, etrg, tmp_path):
    a_dir, b_dir = etog.save_pretrained(tmp_path / "seg"), etrg.save_pretrained(tmp_path / "grasp")
    adapters = AdapterSet()
    adapters.add("seg", a_dir)
    adapters.add("grasp", b_dir)
    seg, grasp = adapters["seg"], adapters["grasp"]
    assert seg.backbone.clip is grasp.backbone.clip
    counts = adapters.parameter_count()
    clip_params = sum(p.numel() for p in seg.backbone.clip.parameters())
    assert counts["backbone"] == clip_params
    assert counts["total"] == clip_params + etog.parameter_summary()["trainable"] + etrg.parameter_summary()["trainable"]
    x, t, d = _inputs(ctx=20)
    with torch.no_grad():
        assert torch.equal(adapters["seg"](x, t[:, :17]).logits, etog(x, t[:, :17]).logits)
        assert torch.equal(adapters["grasp"](x, t, d).grasp, etrg(x, t, d).grasp)


@pytest.mark.parametrize("bn_first", [False, True])
def test_adapter_set_swaps_batchnorm_statistics(etog, tmp_path, bn_first):
    """An artifact in the release's BatchNorm mode brings its own backbone statistics; selecting
    another adapter must put the CLIP's own back (whichever was loaded first)."""
    drifted = perturbed(create_model("res", "tiny", batchnorm="train", **TINY))
    with torch.no_grad():
        for name, buf in drifted.backbone.clip.named_buffers():
            if name.endswith("running_mean"):
                buf.add_(0.3)
    adapters = AdapterSet()
    plain, bn = etog.save_pretrained(tmp_path / "plain"), drifted.save_pretrained(tmp_path / "bn")
    for name, folder in ([("release_bn", bn), ("plain", plain)] if bn_first else [("plain", plain), ("release_bn", bn)]):
        adapters.add(name, folder)
    x, t, _ = _inputs()
    with torch.no_grad():
        for _ in range(2):  # back and forth
            assert torch.equal(adapters["release_bn"](x, t).logits, drifted(x, t).logits)
            assert torch.equal(adapters["plain"](x, t).logits, etog(x, t).logits)


def test_predict_returns_typed_results_and_batches_sentences(etrg):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (90, 150, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 1.0, (90, 150)).astype(np.float32)
    many = etrg.predict(rgb, ["the red mug", "the apple on the left"], depth=depth)
    one = etrg.predict(rgb, "the apple on the left", depth=depth)
    assert len(many) == 2 and many[1].text == one.text
    assert one.probability.shape == (90, 150) and one.mask.dtype == bool
    np.testing.assert_allclose(many[1].probability, one.probability, atol=1e-5)
    d = one.to_dict()
    assert set(d) >= {"text", "mask_area", "mask_box", "score", "grasps"}
    assert all(set(g) >= {"x", "y", "angle", "width", "score"} for g in d["grasps"])
    fast = etrg.predict(rgb, "the apple on the left", depth=depth, precision="bf16")
    assert np.abs(fast.probability - one.probability).max() < 0.05
    with pytest.raises(InputError, match="fuses depth"):
        etrg.predict(rgb, "the mug")
    with pytest.raises(InputError, match="must match"):
        etrg.predict(rgb, "the mug", depth=depth[:80])
    with pytest.raises(InputError, match="does not exist"):
        etrg.predict("/no/such/image.png", "the mug", depth=depth)
    with pytest.raises(InputError, match="text"):
        etrg.predict(rgb, "", depth=depth)
    for bad in (np.nan, np.inf, -np.inf):  # an error naming the problem, not a Prediction with RuntimeWarnings
        arr = rgb.astype(np.float32) / 255
        arr[5, 7, 1] = bad
        with pytest.raises(InputError, match=r"image array has .*(NaN|infinite).*\(5, 7\)"):
            etrg.predict(arr, "the mug", depth=depth)
    holes = depth.copy()
    holes[:10] = np.nan  # missing depth is a sensor's "no return", as 0 in OCID's PNGs: accepted
    assert np.isfinite(etrg.predict(rgb, "the mug", depth=holes).probability).all()


def test_predictor_ranks_grasps_by_the_predicted_mask_when_asked(etrg, monkeypatch):
    """The quality map is weighed by the sentence's own mask probability (clipped to [0, 1]) only
    with grasps_on_predicted_mask=True; the weighing itself is tested in test_grasp.py."""
    import groundgrasp.inference as inference
    from groundgrasp.inference import Predictor

    factors = []
    real = inference.decode_grasps_letterboxed
    monkeypatch.setattr(inference, "decode_grasps_letterboxed",
                        lambda *a, quality_factor=None, **k: factors.append(quality_factor) or real(*a, quality_factor=quality_factor, **k))
    rng = np.random.default_rng(1)
    rgb, depth = rng.integers(0, 255, (90, 150, 3), dtype=np.uint8), rng.uniform(0.5, 1.0, (90, 150)).astype(np.float32)
    plain = Predictor(etrg)(rgb, "the mug", depth)
    on_mask = Predictor(etrg, grasps_on_predicted_mask=True)(rgb, "the mug", depth)
    assert factors[0] is None
    np.testing.assert_array_equal(factors[1], np.clip(on_mask.probability, 0, 1))
    np.testing.assert_array_equal(plain.probability, on_mask.probability)
    # left unset, the option follows what the model's checkpoint or artifact records; said, it wins
    monkeypatch.setattr(etrg, "recorded_decoding", {"grasps_on_predicted_mask": True}, raising=False)
    assert Predictor(etrg).grasps_on_predicted_mask and not Predictor(etrg, grasps_on_predicted_mask=False).grasps_on_predicted_mask


def test_a_model_saved_straight_after_training_records_its_decoding(tmp_path):
    """`module.model.save_pretrained()` in Python, with no checkpoint in between, records the
    decoding the run evaluated with, as exporting its checkpoint does."""
    from groundgrasp.training.module import GroundingTask

    config = create_model("rgs", "tiny", depth_weights=None, **TINY).config
    for on_mask in (True, False):
        module = GroundingTask(model=config, metrics={"grasps_on_predicted_mask": on_mask})
        module.model.save_pretrained(tmp_path / str(on_mask))
        saved = json.loads((tmp_path / str(on_mask) / CONFIG_NAME).read_text())
        assert saved["decoding"] == {"grasps_on_predicted_mask": on_mask}
        assert from_pretrained(tmp_path / str(on_mask)).recorded_decoding == {"grasps_on_predicted_mask": on_mask}


def test_predict_command_writes_overlay_and_json(etrg, tmp_path):
    folder = etrg.save_pretrained(tmp_path / "etrg")
    rng = np.random.default_rng(0)
    image, depth = tmp_path / "scene.png", tmp_path / "depth.png"
    cv2.imwrite(str(image), rng.integers(0, 255, (96, 128, 3), dtype=np.uint8))
    cv2.imwrite(str(depth), rng.integers(400, 900, (96, 128)).astype(np.uint16))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "src/predict.py", f"ckpt={folder}", f"image={image}", f"depth={depth}",
           "text=[the red mug,the ball on the left]", f"out={tmp_path / 'out'}"]
    subprocess.run(cmd, check=True, cwd=ROOT, env=env, capture_output=True)
    record = json.loads((tmp_path / "out" / "scene.json").read_text())
    assert [p["text"] for p in record["predictions"]] == ["the red mug", "the ball on the left"]
    assert record["image_size"] == [96, 128] and "grasps" in record["predictions"][0]
    picture = cv2.imread(str(tmp_path / "out" / "scene.png"))
    assert picture.shape[1] == 2 * 128  # one panel per sentence
    # bad inputs: a text file as the image, a depth of another size; both before any model is built
    not_image = tmp_path / "notes.png"
    not_image.write_text("hello")
    bad = subprocess.run(cmd[:3] + [f"image={not_image}"] + cmd[4:], cwd=ROOT, env=env, capture_output=True, text=True)
    assert bad.returncode != 0 and "not an image" in bad.stderr
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.full((50, 50), 500, np.uint16))
    bad = subprocess.run(cmd[:4] + [f"depth={small}"] + cmd[5:], cwd=ROOT, env=env, capture_output=True, text=True)
    assert bad.returncode != 0 and "must match" in bad.stderr


@pytest.mark.parametrize("arch", ["tiny", "tiny_vit"])
def test_one_image_for_several_sentences_equals_repeating_it(arch):
    """Batch 1 image (+ depth) with N sentences runs the text-independent part once; the result
    equals giving the image N times."""
    model = perturbed(create_model("rgs", arch, depth_weights=None, **TINY))
    x, t, d = _inputs(n=3, ctx=20)
    with torch.no_grad():
        shared = model(x[:1], t, d[:1])
        repeated = model(x[:1].expand(3, -1, -1, -1), t, d[:1].expand(3, -1, -1, -1))
    torch.testing.assert_close(shared.logits, repeated.logits, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(shared.grasp, repeated.grasp, atol=1e-5, rtol=1e-4)
    with pytest.raises(ValueError, match="2 images for 3 sentences"):
        model(x[:2], t, d[:2])


def test_torch_hub_loads_an_artifact(etog, tmp_path):
    folder = etog.save_pretrained(tmp_path / "a")
    model = torch.hub.load(str(ROOT), "from_pretrained", str(folder), source="local", trust_repo=True)
    x, t, _ = _inputs()
    with torch.no_grad():
        assert torch.equal(model(x, t).logits, etog(x, t).logits)


def test_predict_for_etrgb_returns_affordance_maps_and_a_best_grasp(tmp_path):
    from groundgrasp.inference import overlay_picture

    model = perturbed(create_model("rga", "tiny", image_size=128, dim=64, decoder_ffn_dim=64, depth=False))
    rgb = np.random.default_rng(0).integers(0, 255, (224, 224, 3), dtype=np.uint8)
    pred = model.predict(rgb, "pick up the red cube")
    assert pred.affordance.shape == (6, 224, 224) and pred.affordance_angles == (0.0, 30.0, 60.0, 90.0, 120.0, 150.0)
    best = pred.best_affordance
    assert pred.affordance[best["rotation"], int(best["y"]), int(best["x"])] == pytest.approx(pred.affordance.max())
    np.testing.assert_allclose(pred.probability, pred.affordance.max(axis=0))
    assert "affordance" in pred.to_dict() and overlay_picture(rgb, [pred]).shape[1] == 224


@pytest.mark.parametrize("backbone", ["tiny", "tiny_vit"])
def test_frame_cache_reuses_a_frames_features_and_changes_no_output(backbone, monkeypatch):
    """A further question about a frame already seen skips its sentence-independent part (the
    image path up to the first fusion and the depth branch) and answers exactly as without it."""
    from groundgrasp.inference import Predictor

    model = perturbed(create_model("rgs", backbone, depth_weights=None, **TINY))
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 255, (90, 150, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 1.0, (90, 150)).astype(np.float32)
    calls = {"n": 0}
    real = type(model).encode_frame

    def counted(self, *a, **k):
        calls["n"] += 1
        return real(self, *a, **k)

    monkeypatch.setattr(type(model), "encode_frame", counted)
    cached, plain = Predictor(model, frame_cache=2), Predictor(model, frame_cache=0)
    for text in ("the red mug", "the apple on the left", ["the mug", "the bowl"]):
        got, want = cached(rgb, text, depth=depth), plain(rgb, text, depth=depth)
        for g, w in zip(got if isinstance(got, list) else [got], want if isinstance(want, list) else [want]):
            np.testing.assert_allclose(g.probability, w.probability, atol=1e-5)
            assert [x.as_array().tolist() for x in g.grasps] == [x.as_array().tolist() for x in w.grasps]
    assert calls["n"] == 1  # one frame: encoded once for the four sentences
    cached(rgb, "the mug", depth=depth * 1.01)  # other depth: another frame
    cached(rgb[::-1].copy(), "the mug", depth=depth)
    assert calls["n"] == 3 and len(cached._frames) == 2  # at most frame_cache frames kept
