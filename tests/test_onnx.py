"""ONNX export and the ONNX Runtime backend: outputs equal PyTorch fp32 within 1e-3, the same
predictions through Predictor and src/predict.py, and clear errors for files it cannot use."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch
from conftest import ROOT, perturbed

from groundgrasp import create_model
from groundgrasp.inference import Predictor

pytest.importorskip("onnxruntime")
TINY = {"image_size": 128, "dim": 64, "decoder_ffn_dim": 64}
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}


def reuse_export(monkeypatch, path) -> list:
    """`Predictor(model, backend=...)` exports the model on the spot with `export_onnx`. The export
    itself is tested where `path` was written, from the same model, so the on-the-spot path gets a
    copy of that file instead of a second export (a minute here): what is left to test is the
    wiring around it. Returns the models it was asked to export."""
    import shutil

    import groundgrasp.onnx_export

    asked = []

    def copy(model, out, opset=18):
        asked.append(model)
        shutil.copyfile(path, out)
        return out

    monkeypatch.setattr(groundgrasp.onnx_export, "export_onnx", copy)
    return asked


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A tiny ETRG-A with depth, saved as an artifact and exported with the command line."""
    tmp = tmp_path_factory.mktemp("onnx")
    model = perturbed(create_model("rgs", "tiny", depth_weights=None, **TINY))
    folder = model.save_pretrained(tmp / "etrg")
    out = tmp / "etrg.onnx"
    run = subprocess.run([sys.executable, "-m", "groundgrasp.hub", "export-onnx", str(folder), str(out)],
                         env=ENV, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "wrote" in run.stdout and out.is_file()
    return model, out, tmp


def test_onnx_outputs_equal_pytorch_fp32(exported):
    from groundgrasp.onnx_export import load_onnx

    model, path, _ = exported
    onnx_model = load_onnx(path)
    assert onnx_model.task == "rgs" and onnx_model.use_depth and onnx_model.backbone.image_size == 128
    g = torch.Generator().manual_seed(0)
    image, depth = torch.randn(1, 3, 128, 128, generator=g), torch.rand(1, 1, 128, 128, generator=g)
    tokens = torch.zeros(2, 20, dtype=torch.long)
    tokens[0, :4] = torch.tensor([49406, 320, 1125, 49407])
    tokens[1, :6] = torch.tensor([49406, 518, 3360, 530, 518, 49407])
    with torch.no_grad():
        want = model(image, tokens, depth)
    got = onnx_model(image, tokens, depth)
    assert (got.logits - want.logits).abs().max() < 1e-3
    assert (got.grasp - want.grasp).abs().max() < 1e-3


def test_onnxruntime_predictor_and_predict_command_match_pytorch(exported):
    from groundgrasp.onnx_export import load_onnx

    model, path, tmp = exported
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (96, 150, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 1.0, (96, 150)).astype(np.float32)
    torch_preds = Predictor(model)(rgb, ["the red mug", "the apple"], depth=depth)
    onnx_preds = Predictor(load_onnx(path))(rgb, ["the red mug", "the apple"], depth=depth)
    for a, b in zip(torch_preds, onnx_preds):
        assert np.abs(a.probability - b.probability).max() < 1e-3
        assert [round(g.x) for g in a.grasps] == [round(g.x) for g in b.grasps]
    image, dpath = tmp / "scene.png", tmp / "depth.png"
    cv2.imwrite(str(image), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(dpath), (depth * 1000).astype(np.uint16))
    run = subprocess.run([sys.executable, str(ROOT / "src" / "predict.py"), f"ckpt={path}", f"image={image}", f"depth={dpath}",
                          "text=the red mug", f"out={tmp / 'pred'}"], env=ENV, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    record = json.loads((tmp / "pred" / "scene.json").read_text())
    want = Predictor(load_onnx(path))(rgb, "the red mug", depth=str(dpath))  # the same inputs, through the PNG
    got = record["predictions"][0]
    assert record["task"] == "rgs" and got["mask_area"] == want.area and len(got["grasps"]) == len(want.grasps)


def test_vit_exports_and_onnx_refuses_what_it_cannot_use(tmp_path, monkeypatch):
    from groundgrasp.onnx_export import OnnxExportError, export_onnx, load_onnx

    model = perturbed(create_model("res", "tiny_vit", **TINY))
    path = export_onnx(model, tmp_path / "etog_vit.onnx")
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 255, (80, 120, 3), dtype=np.uint8)
    a = Predictor(model)(rgb, "the mug")
    asked = reuse_export(monkeypatch, path)
    b = Predictor(model, backend="onnxruntime")(rgb, "the mug")  # exported on the spot
    assert asked == [model]
    monkeypatch.undo()
    c = Predictor(load_onnx(path))(rgb, "the mug")
    assert np.abs(a.probability - b.probability).max() < 1e-3 and np.abs(a.probability - c.probability).max() < 1e-3
    with pytest.raises(OnnxExportError, match="does not exist"):
        load_onnx(tmp_path / "missing.onnx")
    (tmp_path / "garbage.onnx").write_bytes(b"not a protobuf at all")
    with pytest.raises(OnnxExportError, match="not a readable ONNX file"):
        load_onnx(tmp_path / "garbage.onnx")
    import onnx

    proto = onnx.load(str(path))
    del proto.metadata_props[:]
    onnx.save(proto, str(tmp_path / "foreign.onnx"))
    with pytest.raises(OnnxExportError, match="not exported by groundgrasp"):
        load_onnx(tmp_path / "foreign.onnx")
    with pytest.raises(OnnxExportError, match="should end in .onnx"):
        export_onnx(model, tmp_path / "model.bin")
    with pytest.raises(ValueError, match="PyTorch options"):
        Predictor(load_onnx(path), precision="bf16")


def test_aoti_package_runs_in_a_new_process_without_compiling(tmp_path):
    """`export-aoti` compiles once; a new process loads the .pt2 and predicts as PyTorch does."""
    from groundgrasp.onnx_export import OnnxExportError, load_exported

    model = perturbed(create_model("res", "tiny", **TINY))
    folder = model.save_pretrained(tmp_path / "etog")
    out = tmp_path / "etog.pt2"
    run = subprocess.run([sys.executable, "-m", "groundgrasp.hub", "export-aoti", str(folder), str(out)],
                         env=ENV, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-2000:]
    rng = np.random.default_rng(2)
    rgb = rng.integers(0, 255, (80, 120, 3), dtype=np.uint8)
    np.save(tmp_path / "rgb.npy", rgb)
    code = ("import sys, time, json, numpy as np; t = time.perf_counter(); "
            "from groundgrasp.hub.loading import load_model; from groundgrasp.inference import Predictor; "
            f"p = Predictor(load_model({str(out)!r})); r = p(np.load({str(tmp_path / 'rgb.npy')!r}), 'the mug'); "
            f"np.save({str(tmp_path / 'prob.npy')!r}, r.probability); print(p.backend, time.perf_counter() - t)")
    child = subprocess.run([sys.executable, "-c", code], env=ENV, capture_output=True, text=True, timeout=600)
    assert child.returncode == 0, child.stderr[-2000:]
    assert child.stdout.split()[0] == "aoti"
    want = Predictor(model)(rgb, "the mug").probability
    assert np.abs(np.load(tmp_path / "prob.npy") - want).max() < 1e-3
    (tmp_path / "bad.pt2").write_bytes(b"not a zip")
    with pytest.raises(OnnxExportError, match="not a package written by"):
        load_exported(tmp_path / "bad.pt2")
    with pytest.raises(OnnxExportError, match=r"a \.onnx or a \.pt2"):
        load_exported(tmp_path / "model.bin")


def test_quantize_onnx_writes_an_int8_graph_calibrated_on_the_users_frames(exported):
    """`quantize-onnx` with a JSON-lines list of frames: an int8 QDQ graph that keeps the model's
    metadata, predicts through Predictor, and stays near fp32; bad lists are refused."""
    import onnx

    from groundgrasp.onnx_export import OnnxExportError, load_onnx, quantize_onnx

    model, path, tmp = exported
    rng = np.random.default_rng(3)
    lines = []
    for i in range(4):  # frames in the formats a robot writes: an RGB PNG and a millimetre depth PNG
        rgb = rng.integers(0, 255, (96, 150, 3), dtype=np.uint8)
        cv2.imwrite(str(tmp / f"cal{i}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(tmp / f"cal{i}_depth.png"), rng.integers(500, 1000, (96, 150)).astype(np.uint16))
        lines.append(json.dumps({"image": f"cal{i}.png", "text": "the red mug", "depth": f"cal{i}_depth.png"}))
    (tmp / "frames.jsonl").write_text("\n".join(lines) + "\n")
    out = tmp / "etrg.int8.onnx"
    run = subprocess.run([sys.executable, "-m", "groundgrasp.hub", "quantize-onnx", str(path), str(out),
                          "--calibration", str(tmp / "frames.jsonl")], env=ENV, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-2000:]
    assert "calibrated on 4 frames" in run.stdout
    # int8 weights for the image encoders (the CLIP image tower, the depth branch), fp32 elsewhere
    encoders = ("model.backbone.clip.visual", "model.depth_encoder")
    source = onnx.load(str(path)).graph
    encoder_convs = {n.input[1] for n in source.node if n.op_type == "Conv" and n.input[1].startswith(encoders)}
    graph = onnx.load(str(out)).graph
    int8 = {t.name.removesuffix("_quantized") for t in graph.initializer if t.data_type == onnx.TensorProto.INT8}
    assert len(encoder_convs) >= 10 and encoder_convs <= int8
    assert all(name.startswith(encoders) for name in int8), sorted(n for n in int8 if not n.startswith(encoders))[:5]
    int8 = load_onnx(out)
    assert int8.quantization["calibration_frames"] == 4 and int8.quantization["quantized_nodes"] >= len(encoder_convs)
    assert int8.task == "rgs" and int8.use_depth
    assert load_onnx(path).quantization is None
    rgb = rng.integers(0, 255, (96, 150, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 1.0, (96, 150)).astype(np.float32)
    a, b = Predictor(load_onnx(path))(rgb, "the red mug", depth=depth), Predictor(int8)(rgb, "the red mug", depth=depth)
    assert a.probability.shape == b.probability.shape
    assert np.corrcoef(a.probability.ravel(), b.probability.ravel())[0, 1] > 0.9  # near fp32, not equal
    # one encoder alone, ranges from percentiles (the command line's --scope depth --calibration-method percentile)
    run = subprocess.run([sys.executable, "-m", "groundgrasp.hub", "quantize-onnx", str(path), str(tmp / "depth.int8.onnx"),
                          "--calibration", str(tmp / "frames.jsonl"), "--scope", "depth", "--calibration-method",
                          "percentile"], env=ENV, capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-2000:]
    depth_only = load_onnx(tmp / "depth.int8.onnx")
    assert depth_only.quantization["scopes"] == ["model.depth_encoder"]
    assert depth_only.quantization["calibration"] == "percentile"
    graph = onnx.load(str(tmp / "depth.int8.onnx")).graph
    int8_names = [t.name for t in graph.initializer if t.data_type == onnx.TensorProto.INT8]
    assert int8_names and all(name.startswith("model.depth_encoder") for name in int8_names)
    with pytest.raises(OnnxExportError, match="already quantised"):
        quantize_onnx(out, tmp / "twice.onnx", [])
    with pytest.raises(OnnxExportError, match=r"calibration must be one of minmax, percentile, entropy, got 'kl'"):
        quantize_onnx(path, tmp / "bad.onnx", [], calibration="kl")
    with pytest.raises(OnnxExportError, match=r"calibration feed 0 has inputs"):
        quantize_onnx(path, tmp / "bad.onnx", [{"image": np.zeros((1, 3, 64, 64), np.float32)}])
    (tmp / "broken.jsonl").write_text('{"image": "cal0.png", "text": "a"}\nnot json\n')
    run = subprocess.run([sys.executable, "-m", "groundgrasp.hub", "quantize-onnx", str(path), str(tmp / "x.onnx"),
                          "--calibration", str(tmp / "broken.jsonl")], env=ENV, capture_output=True, text=True, timeout=300)
    assert run.returncode == 2 and "broken.jsonl, line 2: not JSON" in run.stderr
    assert not (tmp / "x.onnx").exists() and not list(tmp.glob(".x.onnx*"))


def test_openvino_backend_matches_pytorch_runs_int8_and_refuses_what_it_cannot_use(exported, monkeypatch):
    """backend="openvino": the exported file compiled by OpenVINO predicts as PyTorch fp32 does
    (within 1e-3), bf16 within the bf16 tolerance where the CPU has bf16 kernels, the int8 graph
    near fp32; inputs of another size and a missing OpenVINO are clear errors."""
    pytest.importorskip("openvino")
    import groundgrasp.onnx_export
    from groundgrasp.onnx_export import (
        OnnxExportError,
        load_exported,
        load_onnx,
        load_openvino,
        openvino_has_bf16,
        quantize_onnx,
    )

    model, path, tmp = exported
    monkeypatch.setattr(groundgrasp.onnx_export, "OPENVINO_CACHE", tmp / "ov-cache")  # not the user's ~/.cache
    rng = np.random.default_rng(4)
    rgb = rng.integers(0, 255, (96, 150, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 1.0, (96, 150)).astype(np.float32)
    sentences = ["the red mug", "the apple"]
    want = Predictor(model)(rgb, sentences, depth=depth)
    asked = reuse_export(monkeypatch, path)
    for predictor in (Predictor(load_openvino(path, threads=1)), Predictor(load_onnx(path), backend="openvino"),
                      Predictor(model, backend="openvino")):  # a file, an ONNX Runtime model, a PyTorch model exported on the spot
        assert predictor.backend == "openvino"
        got = predictor(rgb, sentences, depth=depth)
        for a, b in zip(want, got):  # two sentences: each call's outputs are copied out of OpenVINO's buffers
            assert np.abs(a.probability - b.probability).max() < 1e-3
            assert [round(g.x) for g in a.grasps] == [round(g.x) for g in b.grasps]
    assert asked == [model]
    if openvino_has_bf16():
        got = Predictor(load_openvino(path, precision="bf16"), precision="bf16")(rgb, sentences, depth=depth)
        assert max(np.abs(a.probability - b.probability).max() for a, b in zip(want, got)) < 0.03
    else:
        with pytest.raises(ValueError, match="bfloat16 kernels"):
            load_openvino(path, precision="bf16")
    with pytest.raises(ValueError, match="compiled for precision='fp32'"):
        Predictor(load_openvino(path), precision="bf16")
    with pytest.raises(ValueError, match="already an exported onnxruntime model"):
        Predictor(load_onnx(path), backend="aoti")
    with pytest.raises(OnnxExportError, match="cannot run on backend='aoti'"):
        load_exported(path, backend="aoti")
    ov_model = load_openvino(path)
    tokens = torch.zeros(1, 20, dtype=torch.long)
    with pytest.raises(ValueError, match="takes 128x128 image input, got"):
        ov_model(torch.zeros(1, 3, 96, 96), tokens, torch.zeros(1, 1, 96, 96))
    with pytest.raises(ValueError, match="takes 20 tokens"):
        ov_model(torch.zeros(1, 3, 128, 128), tokens[:, :10], torch.zeros(1, 1, 128, 128))
    # the int8 (QDQ) graph runs on OpenVINO's int8 kernels and stays near fp32
    g = torch.Generator().manual_seed(5)
    tokens[0, :4] = torch.tensor([49406, 320, 1125, 49407])  # a sentence: all-padding tokens give empty ranges
    feeds = [{"image": torch.randn(1, 3, 128, 128, generator=g).numpy(), "tokens": tokens.numpy(),
              "depth": torch.rand(1, 1, 128, 128, generator=g).numpy()} for _ in range(2)]
    int8 = quantize_onnx(path, tmp / "etrg.ov.int8.onnx", feeds)
    a, b = want[0], Predictor(load_openvino(int8))(rgb, sentences[0], depth=depth)
    assert np.corrcoef(a.probability.ravel(), b.probability.ravel())[0, 1] > 0.9
    # the command line
    image, dpath = tmp / "ov_scene.png", tmp / "ov_depth.png"
    cv2.imwrite(str(image), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(dpath), (depth * 1000).astype(np.uint16))
    run = subprocess.run([sys.executable, str(ROOT / "src" / "predict.py"), f"ckpt={path}", f"image={image}", f"depth={dpath}",
                          "text=the red mug", "backend=openvino", f"out={tmp / 'ov_pred'}"],
                         env={**ENV, "GROUNDGRASP_OPENVINO_CACHE": str(tmp / "ov-cache")}, capture_output=True,
                         text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    record = json.loads((tmp / "ov_pred" / "ov_scene.json").read_text())
    assert record["predictions"][0]["mask_area"] == Predictor(model)(rgb, "the red mug", depth=str(dpath)).area
    monkeypatch.setitem(sys.modules, "openvino", None)  # as if not installed
    with pytest.raises(ImportError, match=r"openvino is not installed .* pip install 'groundgrasp\[openvino\]'"):
        load_openvino(path)
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    with pytest.raises(ImportError, match=r"onnxruntime is not installed .* pip install 'groundgrasp\[onnx\]'"):
        load_onnx(path)


def test_openvino_compile_cache_is_per_precision_and_rebuilds_a_damaged_entry(exported, tmp_path):
    """A restarted process loads the compiled model from the cache with the same answers; fp32
    and bf16 compiles of one file never share an entry (OpenVINO's own key would: NaN answers);
    a blob with flipped bytes is removed with a warning and rebuilt, never used."""
    pytest.importorskip("openvino")
    from groundgrasp.onnx_export import load_openvino, openvino_has_bf16

    _, path, _ = exported
    cache = tmp_path / "ov-cache"
    g = torch.Generator().manual_seed(6)
    image, depth = torch.randn(1, 3, 128, 128, generator=g), torch.rand(1, 1, 128, 128, generator=g)
    tokens = torch.zeros(1, 20, dtype=torch.long)
    tokens[0, :4] = torch.tensor([49406, 320, 1125, 49407])
    precisions = ("fp32", "bf16") if openvino_has_bf16() else ("fp32",)
    want = {p: load_openvino(path, 1, p, cache_dir=None)(image, tokens, depth).logits for p in precisions}
    for p in precisions + precisions:  # each compiled into the cache, then loaded from it
        got = load_openvino(path, 1, p, cache_dir=cache)(image, tokens, depth).logits
        assert torch.isfinite(got).all() and (got - want[p]).abs().max() < 1e-5, p
    folders = sorted(f.name for f in cache.iterdir())
    assert len(folders) == len(precisions) and all(f"-{p}-t1-" in f for f, p in zip(folders, sorted(precisions)))
    torch.save({"image": image, "tokens": tokens, "depth": depth}, tmp_path / "inputs.pt")
    code = ("import torch, sys; from groundgrasp.onnx_export import load_openvino; x = torch.load(sys.argv[1]); "
            f"m = load_openvino({str(path)!r}, 1, 'fp32', cache_dir={str(cache)!r}); "
            "torch.save(m(x['image'], x['tokens'], x['depth']).logits, sys.argv[2])")
    child = subprocess.run([sys.executable, "-c", code, str(tmp_path / "inputs.pt"), str(tmp_path / "out.pt")], env=ENV,
                           capture_output=True, text=True, timeout=300)
    assert child.returncode == 0, child.stderr[-2000:]
    assert (torch.load(tmp_path / "out.pt") - want["fp32"]).abs().max() < 1e-5
    blob = next((cache / next(f for f in folders if "-fp32-" in f)).glob("*.blob"))
    blob.chmod(0o644)
    data = bytearray(blob.read_bytes())
    for i in range(len(data) // 2, len(data) // 2 + 4096):  # damaged in place: same size, OpenVINO alone would load it
        data[i] ^= 0xFF
    blob.write_bytes(bytes(data))
    with pytest.warns(RuntimeWarning, match="does not match its recorded SHA-256"):
        got = load_openvino(path, 1, "fp32", cache_dir=cache)(image, tokens, depth).logits
    assert (got - want["fp32"]).abs().max() < 1e-5
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # the rebuilt entry passes its check
        load_openvino(path, 1, "fp32", cache_dir=cache)


def test_quantize_command_offers_the_library_choices(capsys):
    """`quantize-onnx --scope / --calibration-method` list exactly what quantize_onnx accepts."""
    from groundgrasp.hub.__main__ import main
    from groundgrasp.onnx_export import CALIBRATION_METHODS, SCOPE_CHOICES

    for flag, valid in (("--scope", SCOPE_CHOICES), ("--calibration-method", CALIBRATION_METHODS)):
        with pytest.raises(SystemExit):
            main(["quantize-onnx", "in.onnx", "out.onnx", "--calibration", "frames.jsonl", flag, "bogus"])
        message = capsys.readouterr().err.split("invalid choice: 'bogus'")[1]
        offered = [c.strip(" '()\n") for c in message.split("choose from", 1)[1].split(",")]
        assert offered == list(valid), offered
