"""Exported models: ONNX (run by ONNX Runtime or by OpenVINO) and AOTInductor packages (compiled
ahead of time by PyTorch, so that a restarted process pays no compile), as `Predictor` backends.

    python -m groundgrasp.hub export-onnx <artifact or .ckpt> model.onnx
    python -m groundgrasp.hub export-aoti <artifact or .ckpt> model.pt2
    python -m groundgrasp.hub quantize-onnx model.onnx model.int8.onnx --calibration frames.jsonl
    Predictor(load_exported("model.onnx"))      # or Predictor(model, backend="onnxruntime")
    Predictor(load_openvino("model.int8.onnx", precision="bf16"))   # OpenVINO: AMX / VNNI kernels
    python src/predict.py ckpt=model.pt2 image=... text=...

The graph is exported with `torch.onnx.export(dynamo=True)` for one image and one sentence at the
model's own image size and context length (the frozen CLIP included: an ONNX file is the whole
model, unlike an artifact); several sentences run as several calls. The model's config and
backbone identity travel in the file's metadata, so the runtime side letterboxes, tokenises and
decodes exactly as the PyTorch side does. Tested: outputs equal PyTorch fp32 within 1e-3.

`quantize_onnx` turns an exported fp32 graph into an int8 one (ONNX Runtime's static QDQ
quantisation: per-channel int8 weights, uint8 activations with ranges calibrated on frames the
user supplies), for CPUs where int8 arithmetic is the fastest they have; its agreement with fp32
is a measurement (`benchmarks/bench_onnx_int8.py`), not a guarantee.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

METADATA_KEY = "groundgrasp"


class OnnxExportError(RuntimeError):
    pass


def _require(module: str, extra: str):
    """`import module`, or an ImportError that names the extra providing it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise ImportError(f"{module} is not installed (it comes with the {extra!r} extra): pip install 'groundgrasp[{extra}]' "
                          f"(from a checkout: pip install -e \".[{extra}]\")") from e


class _Outputs(nn.Module):
    """The model with tensor outputs only (ONNX has no dataclasses)."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, image, tokens, depth=None):
        out = self.model(image, tokens, depth)
        return (out.logits, out.grasp) if self.model.task == "rgs" else (out.logits,)


def _example_inputs(model):
    """(example args, input names, output names) for one image and one sentence."""
    size, ctx = model.backbone.image_size, model.backbone.context_length
    image = torch.zeros(1, 3, size, size)
    tokens = torch.zeros(1, ctx, dtype=torch.long)
    tokens[0, :3] = torch.tensor([49406, 320, 49407])
    args = (image, tokens, torch.zeros(1, 1, size, size)) if getattr(model, "use_depth", False) else (image, tokens)
    return args, ["image", "tokens", "depth"][: len(args)], ["logits", "grasp"] if model.task == "rgs" else ["logits"]


def _meta(model, names: list[str], outputs: list[str]) -> dict[str, Any]:
    return {"task": model.task, "config": model.config, "identity": model.identity.to_dict(), "inputs": names, "outputs": outputs}


def _prepare_export(model, out, suffix: str, what: str):
    """What both exports start with: the output path checked, the model in eval float32, its
    example inputs, the destination folder made."""
    out = Path(out).expanduser()
    if out.suffix != suffix:
        raise OnnxExportError(f"{out}: {what} should end in {suffix}")
    model = model.eval().float()
    args, names, outputs = _example_inputs(model)
    out.parent.mkdir(parents=True, exist_ok=True)
    return out, model, args, names, outputs


@contextlib.contextmanager
def _projector_taps(model):
    """Export the projector's per-sample convolution as a matrix product and a shifted sum of its
    taps (`DynamicKernelProjector.tap_matmul`; equal up to rounding): OpenVINO bf16 ran the
    grouped-convolution form at 250 / 156 ms and this one at 190 / 105 ms (ETRG-A / ETOG RN50,
    416 px, 2 threads, the AMX Xeon)."""
    from .modules.decoder import DynamicKernelProjector

    projectors = [m for m in model.modules() if isinstance(m, DynamicKernelProjector)]
    before = [p.tap_matmul for p in projectors]
    for p in projectors:
        p.tap_matmul = True
    try:
        yield
    finally:
        for p, b in zip(projectors, before):
            p.tap_matmul = b


def export_onnx(model, out: str | Path, opset: int = 18) -> Path:
    """Write `model` (eval mode, float32) as an ONNX file; returns its path."""
    out, model, args, names, outputs = _prepare_export(model, out, ".onnx", "an ONNX file")
    tmp = out.with_name(f".{out.name}.tmp")
    try:
        with _projector_taps(model):
            program = torch.onnx.export(_Outputs(model).eval(), args, input_names=names, output_names=outputs,
                                        dynamo=True, opset_version=opset, verbose=False)
        program.model.metadata_props[METADATA_KEY] = json.dumps(_meta(model, names, outputs), default=str)
        program.save(str(tmp))
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    return out


# What goes int8: the convolutions and matrix products of the two image encoders, the frozen
# CLIP's image tower and the depth branch: most of a forward's arithmetic. The text tower, the
# adapter, the decoder and the projector (whose kernel is computed from the sentence) stay fp32, as
# do LayerNorm, Softmax and the resampling. Measured on an ETRG-A trained on the mini CLIP (64
# validation frames, mask IoU against fp32): 0.964 for the encoders, 0.957 with every
# Conv/MatMul/Gemm; the depth branch alone 0.9999.
QUANTIZED_OPS = ("Conv", "MatMul", "Gemm")
QUANTIZED_SCOPES = ("model.backbone.clip.visual", "model.depth_encoder")
# the named choices of `quantize-onnx --scope` (None: every Conv / MatMul / Gemm)
SCOPE_CHOICES = {"encoders": QUANTIZED_SCOPES, "visual": ("model.backbone.clip.visual",),
                 "depth": ("model.depth_encoder",), "all": None}


def _scopes(node) -> list[str]:
    """The module paths a node of a `torch.onnx.export(dynamo=True)` graph came from."""
    import ast

    for prop in node.metadata_props:
        if prop.key == "pkg.torch.onnx.name_scopes":
            return list(ast.literal_eval(prop.value))
    return []


def calibration_feeds(model, frames: list[dict[str, Any]], base: Path | None = None) -> list[dict[str, np.ndarray]]:
    """ONNX input feeds for `frames` ({"image": path or array, "text": str, "depth": path or
    array}), made by `Predictor.prepare`, the same letterbox and tokeniser as deployment.
    Relative paths are taken from `base`."""
    from .inference import Predictor

    def resolve(v):
        return base / v if base is not None and isinstance(v, str) and not Path(v).is_absolute() else v

    predictor = Predictor(model)
    feeds = []
    for i, frame in enumerate(frames):
        if not isinstance(frame, dict) or "image" not in frame or "text" not in frame:
            raise ValueError(f"calibration frame {i}: expected {{'image': ..., 'text': ..., 'depth': ...}}, got {frame!r}")
        batch, *_ = predictor.prepare(resolve(frame["image"]), str(frame["text"]), resolve(frame.get("depth")))
        feed = {"image": batch["image"].float().numpy(), "tokens": batch["tokens"][:1].long().numpy()}
        if getattr(model, "use_depth", False):
            feed["depth"] = batch["depth"].float().numpy()
        feeds.append(feed)
    return feeds


def read_calibration_list(path: str | Path) -> list[dict[str, Any]]:
    """A JSON-lines file, one frame per line: {"image": ..., "text": ..., "depth": ...}."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise OnnxExportError(f"calibration list {path} does not exist (one JSON object per line: "
                              '{"image": "rgb.png", "text": "the red mug", "depth": "depth.png"})')
    frames = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                frames.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise OnnxExportError(f"{path}, line {n}: not JSON ({e})") from e
    if not frames:
        raise OnnxExportError(f"calibration list {path} has no frames")
    return frames


# the names quantize_onnx takes -> ONNX Runtime's CalibrationMethod members (named: its import is lazy)
CALIBRATION_METHODS = {"minmax": "MinMax", "percentile": "Percentile", "entropy": "Entropy"}


def quantize_onnx(src: str | Path, out: str | Path, feeds: list[dict[str, np.ndarray]],
                  scopes: tuple[str, ...] | None = QUANTIZED_SCOPES, calibration: str = "minmax") -> Path:
    """Write the int8 (QDQ) version of the fp32 groundgrasp ONNX file `src`, its activation
    ranges calibrated (by default min-max) on `feeds` (e.g. `calibration_feeds`); returns its path.
    `scopes`: the module paths whose Conv / MatMul / Gemm go int8 (None: all of them).
    `calibration`: how activation ranges are set from the feeds: "minmax", "percentile" (the
    99.999th percentile of |x|) or "entropy". The metadata is kept, with a "quantization" record added.

    Weights are int8 per channel with 7 bits of range (`reduce_range`): x86 CPUs without VNNI
    compute uint8 x int8 products with an instruction that saturates on full-range weights (ONNX
    Runtime's documentation); on this AVX2 CPU full range gave mask IoU 0.922 against 0.964."""
    import logging

    import onnx
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )

    if calibration not in CALIBRATION_METHODS:
        raise OnnxExportError(f"calibration must be one of {', '.join(CALIBRATION_METHODS)}, got {calibration!r}")

    src_model = OnnxModel(src)  # refuses a missing or foreign file with its reason
    if "quantization" in src_model.meta:
        raise OnnxExportError(f"{src} is already quantised ({src_model.meta['quantization']['format']})")
    out = Path(out).expanduser()
    if out.suffix != ".onnx":
        raise OnnxExportError(f"{out}: an ONNX file should end in .onnx")
    if not feeds:
        raise OnnxExportError("quantize_onnx needs at least one calibration frame")
    expected = {arg.name: tuple(arg.shape) for arg in src_model.session.get_inputs()}
    for i, feed in enumerate(feeds):
        got = {k: tuple(v.shape) for k, v in feed.items()}
        if got != expected:
            raise OnnxExportError(f"calibration feed {i} has inputs {got}; {src} takes {expected}")

    class _Reader(CalibrationDataReader):
        def __init__(self):
            self._it = iter(feeds)

        def get_next(self):
            return next(self._it, None)

    graph = onnx.load(str(src_model.path), load_external_data=False).graph
    candidates = [n for n in graph.node if n.op_type in QUANTIZED_OPS]
    if scopes is None:
        exclude = []
    else:  # the graph as exported: ONNX Runtime's pre-processing would rename nodes and drop their scopes
        exclude = [n.name for n in candidates if not any(s.startswith(tuple(scopes)) for s in _scopes(n))]
        if len(exclude) == len(candidates):
            raise OnnxExportError(f"{src}: no Conv / MatMul / Gemm node comes from {list(scopes)}: nothing to quantise "
                                  "(was it exported by this version's export-onnx?)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    quiet = logging.getLogger().level
    try:
        logging.getLogger().setLevel(logging.ERROR)  # its advice to pre-process, one line per call
        quantize_static(str(src_model.path), str(tmp), _Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                        reduce_range=True, weight_type=QuantType.QInt8, activation_type=QuantType.QUInt8,
                        op_types_to_quantize=list(QUANTIZED_OPS), nodes_to_exclude=exclude,
                        calibrate_method=getattr(CalibrationMethod, CALIBRATION_METHODS[calibration]))
        proto = onnx.load(str(tmp))
        meta = {**src_model.meta, "quantization": {
            "format": "int8 QDQ (ONNX Runtime static quantisation; weights per channel, 7-bit range)",
            "ops": list(QUANTIZED_OPS), "scopes": None if scopes is None else list(scopes),
            "quantized_nodes": len(candidates) - len(exclude), "calibration": calibration, "calibration_frames": len(feeds)}}
        del proto.metadata_props[:]
        proto.metadata_props.add(key=METADATA_KEY, value=json.dumps(meta, default=str))
        onnx.save(proto, str(tmp))
        tmp.replace(out)
    finally:
        logging.getLogger().setLevel(quiet)
        tmp.unlink(missing_ok=True)
    return out


class _Backbone:
    def __init__(self, image_size: int, context_length: int, arch: str):
        self.image_size, self.context_length, self.arch = image_size, context_length, arch


class _ExportedModel:
    """What `Predictor` reads of a model (`task`, `backbone.image_size` / `.context_length`,
    `use_depth`, a call returning the PyTorch model's output type) over a graph that takes one
    image and one sentence."""

    backend = "exported"

    def _read_meta(self, meta: dict[str, Any]) -> None:
        self.meta = meta
        self.task = meta["task"]
        self.config = meta["config"]
        bb = self.config["backbone"]
        self.backbone = _Backbone(int(bb["image_size"]), int(bb["context_length"]), str(bb["name"]))
        self.use_depth = "depth" in meta["inputs"]
        self.quantization = meta.get("quantization")  # None: the fp32 graph

    def eval(self):
        return self

    def _run_one(self, feed: dict[str, np.ndarray]) -> list[np.ndarray]:
        raise NotImplementedError

    def __call__(self, image: torch.Tensor, tokens: torch.Tensor, depth: torch.Tensor | None = None):
        """One graph call per sentence."""
        from .models.etog import SegmentationOutput
        from .models.etrg import GraspSynthesisOutput
        from .models.etrgb import AffordanceOutput

        size, ctx = self.backbone.image_size, self.backbone.context_length
        for name, t in (("image", image), ("depth", depth)):
            if t is not None and tuple(t.shape[-2:]) != (size, size):
                raise ValueError(f"this exported model takes {size}x{size} {name} input, got {tuple(t.shape[-2:])}: "
                                 "Predictor letterboxes frames to that size; call it rather than the graph")
        if tokens.shape[-1] != ctx:
            raise ValueError(f"this exported model takes {ctx} tokens per sentence, got {tokens.shape[-1]}")
        rows: list[list[np.ndarray]] = []
        for i in range(tokens.shape[0]):
            feed: dict[str, Any] = {"image": image[min(i, image.shape[0] - 1):][:1].float().contiguous().numpy(),
                                    "tokens": tokens[i:i + 1].long().numpy()}
            if self.use_depth:
                if depth is None:
                    raise ValueError("this model fuses depth: pass a (B, 1, H, W) depth map")
                feed["depth"] = depth[min(i, depth.shape[0] - 1):][:1].float().contiguous().numpy()
            rows.append(self._run_one(feed))
        outs = [torch.from_numpy(np.concatenate([r[k] for r in rows])) for k in range(len(rows[0]))]
        empty = torch.zeros(0)
        if self.task == "rgs":
            return GraspSynthesisOutput(outs[0], outs[1], empty)
        if self.task == "rga":
            return AffordanceOutput(outs[0], empty)
        return SegmentationOutput(outs[0], empty)


def _onnx_metadata(path: Path) -> dict[str, Any]:
    """The groundgrasp record of an exported ONNX file, or a clear error for a missing, unreadable or foreign one."""
    import onnx

    if not path.is_file():
        raise OnnxExportError(f"ONNX model {path} does not exist (make one with "
                              "`python -m groundgrasp.hub export-onnx <artifact> <out>.onnx`)")
    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception as e:  # noqa: BLE001  (onnx raises several kinds on a bad file)
        raise OnnxExportError(f"{path} is not a readable ONNX file: {e}") from e
    props = {p.key: p.value for p in proto.metadata_props}
    if METADATA_KEY not in props:
        raise OnnxExportError(f"{path} was not exported by groundgrasp (no {METADATA_KEY!r} metadata): "
                              "its preprocessing and outputs are unknown")
    return json.loads(props[METADATA_KEY])


class OnnxModel(_ExportedModel):
    """An exported model on ONNX Runtime."""

    backend = "onnxruntime"

    def __init__(self, path: str | Path, threads: int | None = None):
        ort = _require("onnxruntime", "onnx")
        self.path = Path(path).expanduser()
        self._read_meta(_onnx_metadata(self.path))
        options = ort.SessionOptions()
        if threads:
            options.intra_op_num_threads = int(threads)
        self.session = ort.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])

    def _run_one(self, feed):
        return self.session.run(None, feed)


def _sha256(path: Path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()


def openvino_has_bf16() -> bool:
    """Whether OpenVINO's CPU plugin has native bfloat16 kernels here (AMX or AVX-512 BF16)."""
    import openvino as ov

    return "BF16" in ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")


# OpenVINO's compiled models, cached across processes (a restarted robot process skips the
# compile: 10-20 s for RN50); one folder per file, precision and threads (OpenVinoModel._compile).
OPENVINO_CACHE = Path(os.environ.get("GROUNDGRASP_OPENVINO_CACHE", "~/.cache/groundgrasp/openvino")).expanduser()


class OpenVinoModel(_ExportedModel):
    """An exported ONNX file (fp32, or int8 from `quantize_onnx`) compiled by OpenVINO for this CPU.

    OpenVINO runs the QDQ int8 graph on its int8 kernels (AMX / VNNI where the CPU has them) and,
    with `precision="bf16"`, the float parts in bfloat16 (AMX / AVX-512 BF16). `precision="fp32"`
    keeps floats in fp32 (outputs within 1e-3 of PyTorch fp32, tested). On a CPU without bf16
    kernels, "bf16" is refused rather than emulated: OpenVINO would run it slower than fp32.
    `cache_dir`: where compiled models are kept for the next process ("auto":
    `$GROUNDGRASP_OPENVINO_CACHE`, default ~/.cache/groundgrasp/openvino; None: no cache;
    one folder per file, precision and thread count). A cache entry that fails its SHA-256 check
    or that OpenVINO cannot read is removed with a warning and rebuilt.
    """

    backend = "openvino"

    def __init__(self, path: str | Path, threads: int | None = None, precision: str = "fp32",
                 cache_dir: str | Path | None = "auto"):
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"precision={precision!r}: choose fp32 or bf16")
        ov = _require("openvino", "openvino")
        self.path = Path(path).expanduser()
        self._read_meta(_onnx_metadata(self.path))
        if precision == "bf16" and not openvino_has_bf16():
            raise ValueError("precision='bf16' on the openvino backend needs a CPU with bfloat16 kernels (AMX or AVX-512 BF16), "
                             "which OpenVINO does not report here: use precision='fp32'")
        self.precision = precision
        config = {"INFERENCE_PRECISION_HINT": "bf16" if precision == "bf16" else "f32", "PERFORMANCE_HINT": "LATENCY"}
        if threads:
            config["INFERENCE_NUM_THREADS"] = int(threads)
        self.cache_dir = OPENVINO_CACHE if cache_dir == "auto" else (Path(cache_dir).expanduser() if cache_dir else None)
        self.compiled = self._compile(ov, config)
        self.request = self.compiled.create_infer_request()
        self._outputs = [self.compiled.output(name) for name in self.meta["outputs"]]

    def _compile(self, ov, config: dict):
        """Compile, through the cache when there is one. In one shared CACHE_DIR, OpenVINO gave an
        fp32 and a bf16 compile of one file the same blob, and the bf16 model answered NaN
        (measured); it also loads a blob with flipped bytes without noticing (other outputs:
        measured). So each (file, precision, threads, OpenVINO version) gets its own folder and
        each blob a SHA-256 kept beside it; a blob that does not match is removed, with a warning,
        and rebuilt."""
        core = ov.Core()
        if self.cache_dir is None:
            return core.compile_model(str(self.path), "CPU", config)
        version = re.sub(r"[^A-Za-z0-9.]+", "_", ov.__version__)  # e.g. "2026.5.0-23836-f36b4c17f38-releases/2026/5"
        key = f"{_sha256(self.path)[:16]}-{self.precision}-t{config.get('INFERENCE_NUM_THREADS', 'all')}-ov{version}"
        folder = self.cache_dir / key
        folder.mkdir(parents=True, exist_ok=True)
        record_path = folder / "blobs.sha256.json"
        try:
            record = json.loads(record_path.read_text())
        except (OSError, ValueError):
            record = {}
        verified = {}  # blobs that passed: not hashed again after the compile
        for blob in sorted(folder.glob("*.blob")):
            digest = _sha256(blob)
            if record.get(blob.name) == digest:
                verified[blob.name] = digest
                continue
            warnings.warn(f"OpenVINO compile cache entry {blob} does not match its recorded SHA-256 (a partial write or "
                          "a damaged file): removing it and compiling again", RuntimeWarning, stacklevel=4)
            blob.unlink(missing_ok=True)
        cached = {**config, "CACHE_DIR": str(folder)}
        try:
            compiled = core.compile_model(str(self.path), "CPU", cached)
        except RuntimeError as e:  # a blob OpenVINO cannot read (another build's format)
            warnings.warn(f"OpenVINO could not use its compile cache in {folder} ({str(e).splitlines()[0][:200]}): "
                          "removing it and compiling again", RuntimeWarning, stacklevel=4)
            for blob in folder.glob("*.blob"):
                blob.unlink(missing_ok=True)
            verified = {}
            compiled = core.compile_model(str(self.path), "CPU", cached)
        now = {b.name: verified.get(b.name) or _sha256(b) for b in sorted(folder.glob("*.blob"))}
        if now != record:  # a new blob was written (or an old record was incomplete)
            tmp = record_path.with_name(f".{record_path.name}.{os.getpid()}.tmp")  # processes may share the folder
            tmp.write_text(json.dumps(now))
            tmp.replace(record_path)
        return compiled

    def _run_one(self, feed):
        out = self.request.infer(feed)
        return [np.array(out[o], copy=True) for o in self._outputs]  # the request reuses its buffers on the next call


AOTI_META = "groundgrasp.json"  # the model's config, added to the package's zip


def export_aoti(model, out: str | Path) -> Path:
    """Compile `model` (eval, float32; one image and one sentence) ahead of time with
    AOTInductor into a `.pt2` package: loading it later takes no compile (minutes for RN50)."""
    import zipfile

    out, model, args, names, outputs = _prepare_export(model, out, ".pt2", "an AOTInductor package")
    tmp = out.with_name(f".{out.name}.tmp.pt2")
    try:
        with torch.no_grad():
            program = torch.export.export(_Outputs(model).eval(), args)
        torch._inductor.aoti_compile_and_package(program, package_path=str(tmp))
        with zipfile.ZipFile(tmp, "a") as z:
            z.writestr(AOTI_META, json.dumps(_meta(model, names, outputs), default=str))
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    return out


class AotiModel(_ExportedModel):
    """A `.pt2` package compiled ahead of time by `export_aoti`, run by PyTorch without compiling."""

    backend = "aoti"

    def __init__(self, path: str | Path):
        import zipfile

        self.path = Path(path).expanduser()
        if not self.path.is_file():
            raise OnnxExportError(f"AOTInductor package {self.path} does not exist (make one with "
                                  "`python -m groundgrasp.hub export-aoti <artifact> <out>.pt2`)")
        try:
            with zipfile.ZipFile(self.path) as z:
                meta = json.loads(z.read(AOTI_META))
        except (zipfile.BadZipFile, KeyError, json.JSONDecodeError) as e:
            raise OnnxExportError(f"{self.path} is not a package written by `export-aoti` ({e})") from e
        self._read_meta(meta)
        self.runner = torch._inductor.aoti_load_package(str(self.path))

    def _run_one(self, feed):
        with torch.no_grad():
            outs = self.runner(*[torch.from_numpy(feed[k]) for k in self.meta["inputs"]])
        return [o.numpy() for o in outs]


def load_exported(path: str | Path, threads: int | None = None, backend: str | None = None,
                  precision: str = "fp32") -> _ExportedModel:
    """An exported model by its suffix: `.onnx` (ONNX Runtime, or OpenVINO with
    `backend="openvino"`, where `precision` applies) or `.pt2` (AOTInductor)."""
    path = Path(path).expanduser()
    if path.suffix == ".pt2" and backend in (None, "aoti"):
        return AotiModel(path)
    if path.suffix == ".onnx" and backend in (None, "onnxruntime"):
        return OnnxModel(path, threads)
    if path.suffix == ".onnx" and backend == "openvino":
        return OpenVinoModel(path, threads, precision)
    if path.suffix in (".onnx", ".pt2"):
        raise OnnxExportError(f"{path}: a {path.suffix} file cannot run on backend={backend!r} "
                              "(.onnx: onnxruntime or openvino; .pt2: aoti)")
    raise OnnxExportError(f"{path}: an exported model is a .onnx or a .pt2 file")


def load_onnx(path: str | Path, threads: int | None = None) -> OnnxModel:
    return OnnxModel(path, threads)


def load_openvino(path: str | Path, threads: int | None = None, precision: str = "fp32",
                  cache_dir: str | Path | None = "auto") -> OpenVinoModel:
    return OpenVinoModel(path, threads, precision, cache_dir)
