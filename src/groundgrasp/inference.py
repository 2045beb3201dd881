"""Predictions from an image and sentences: `model.predict(image, text, depth=None)`.

Images are letterboxed as in training, every sentence of a call runs in one batch over the same
image, and the outputs are warped back to the image's own pixels: a mask (and its probability),
grasp rectangles (ETRG-A) or affordance maps (ETRG-B), in a small typed result.
"""

from __future__ import annotations

import collections
import contextlib
import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from .data.letterbox import letterbox_image, unletterbox_maps
from .grasp import GraspRectangle, decode_grasps_letterboxed


class InputError(ValueError):
    """An image, depth map or sentence that cannot be used; the message names it."""


def load_image(image: str | Path | np.ndarray | Any) -> np.ndarray:
    """RGB uint8 (h, w, 3) from a path, an array or a PIL image."""
    if isinstance(image, (str, Path)):
        path = Path(image).expanduser()
        if not path.is_file():
            raise InputError(f"image {path} does not exist")
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise InputError(f"image {path} is not an image OpenCV can read")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    arr = np.asarray(image)
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4):
        raise InputError(f"image array of shape {arr.shape}: expected (h, w, 3) RGB")
    if arr.dtype.kind not in "uifb":
        raise InputError(f"image array of dtype {arr.dtype}: expected uint8 (0-255) or float (0-1 or 0-255)")
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        bad = ~np.isfinite(arr)
        raise InputError(f"image array has {int(np.isnan(arr).sum())} NaN and {int(np.isinf(arr).sum())} infinite "
                         f"values (first at pixel (row, col) = {tuple(int(i) for i in np.argwhere(bad)[0][:2])}); "
                         "an image must be finite everywhere")
    if arr.dtype != np.uint8:
        if arr.dtype.kind == "f" and arr.size and float(arr.max()) <= 1.0:
            arr = arr * 255.0
        arr = np.clip(arr, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(arr[..., :3])


def load_depth(depth: str | Path | np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Depth in metres (h, w) from a uint16 millimetre PNG / float image path or an array in metres;
    it must have the image's size."""
    from .data.ocid_vlg import DatasetError, read_depth

    where = "depth array"
    if isinstance(depth, (str, Path)):
        path = Path(depth).expanduser()
        where = f"depth image {path}"
        try:
            d = read_depth(path)
        except DatasetError as e:
            raise InputError(str(e)) from e
    else:
        d = np.asarray(depth, dtype=np.float32)
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[..., 0]
    if d.shape != tuple(shape):
        raise InputError(f"{where} is {d.shape[1]}x{d.shape[0]} (w x h) but the image is {shape[1]}x{shape[0]}; they must match pixel for pixel")
    return d


@dataclass
class Prediction:
    """What a model says about one sentence, in the image's own pixels."""

    text: str
    task: str
    probability: np.ndarray  # (h, w) float32 mask probability (ETRG-B: the best rotation's grasp success)
    threshold: float
    grasps: list[GraspRectangle] = field(default_factory=list)  # ETRG-A: best first
    affordance: np.ndarray | None = None  # ETRG-B: (R, h, w) grasp-success probabilities
    affordance_angles: tuple[float, ...] = ()  # ETRG-B: degrees of each map's closing axis

    @property
    def mask(self) -> np.ndarray:
        return self.probability > self.threshold

    @property
    def area(self) -> int:
        return int(self.mask.sum())

    @property
    def box(self) -> tuple[int, int, int, int] | None:
        """(x0, y0, x1, y1) of the mask, inclusive, or None for an empty mask."""
        ys, xs = np.nonzero(self.mask)
        if len(xs) == 0:
            return None
        return int(xs.min()), int(ys.min()), int(xs.max()), int(ys.max())

    @property
    def score(self) -> float:
        """Mean probability inside the mask (0 for an empty mask): the model's confidence."""
        m = self.mask
        return float(self.probability[m].mean()) if m.any() else 0.0

    @property
    def best_affordance(self) -> dict[str, float] | None:
        """ETRG-B: the argmax over (rotation, y, x): pixel, closing-axis angle, probability."""
        if self.affordance is None:
            return None
        r, y, x = np.unravel_index(int(np.argmax(self.affordance)), self.affordance.shape)
        return {"x": float(x), "y": float(y), "angle": float(self.affordance_angles[r]), "rotation": int(r),
                "score": float(self.affordance[r, y, x])}

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"text": self.text, "task": self.task, "mask_area": self.area, "mask_box": self.box,
                               "score": self.score, "threshold": self.threshold}
        if self.task == "rgs":
            out["grasps"] = [g.to_dict() for g in self.grasps]
        if self.affordance is not None:
            out["affordance"] = self.best_affordance
        return out


class Predictor:
    """Runs a model on (image, sentences[, depth]) with the preprocessing it was trained with.

    `precision="bf16"` runs under CPU/GPU autocast; `channels_last` and `compile` are the other
    speed options (see benchmarks/bench_predict.py for what each buys on a CPU).
    """

    def __init__(self, model, threshold: float = 0.35, top_k: int = 5, precision: str = "fp32",
                 channels_last: bool = False, compile: bool = False, frame_cache: int = 2, backend: str = "torch",
                 grasps_on_predicted_mask: bool | None = None):
        """`grasps_on_predicted_mask` (ETRG-A): rank grasps by their quality times the predicted
        mask's probability, so they lie on the referred object (as `task.metrics.grasps_on_predicted_mask`
        in evaluation); False: by quality alone, as the release decodes; None: as the model's
        checkpoint or artifact records its run evaluated (`model.recorded_decoding`; False where
        it records nothing: an exported model, an artifact from before the record).
        `frame_cache`: how many frames keep their sentence-independent features (the image
        path up to the first fusion, the depth branch), keyed by the pixels' hash: a further
        question about a frame already seen skips that work. 0 turns it off.
        `backend`: "torch", "onnxruntime", "openvino" or "aoti" (an exported model from
        `onnx_export.load_exported`, or a PyTorch model, exported on the spot to a temporary file).
        On "openvino", `precision` is OpenVINO's (bf16 where the CPU has AMX / AVX-512 BF16)."""
        from .onnx_export import OnnxModel, OpenVinoModel, _ExportedModel

        if grasps_on_predicted_mask is None:  # read before an export below replaces the model
            grasps_on_predicted_mask = (getattr(model, "recorded_decoding", None) or {}).get("grasps_on_predicted_mask", False)
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"precision={precision!r}: choose fp32 or bf16")
        if backend not in ("torch", "onnxruntime", "openvino", "aoti"):
            raise ValueError(f"backend={backend!r}: choose torch, onnxruntime, openvino or aoti")
        if backend == "openvino" and isinstance(model, OnnxModel):
            from .onnx_export import load_openvino

            model = load_openvino(model.path, precision=precision)  # the same file, compiled by OpenVINO
        elif backend != "torch" and not isinstance(model, _ExportedModel):
            import tempfile

            from .onnx_export import export_aoti, export_onnx, load_exported

            # held by the predictor: the (large: the CLIP is inside) file goes when the predictor does
            self._export_dir = tempfile.TemporaryDirectory(prefix="groundgrasp-export-")
            folder = Path(self._export_dir.name)
            path = export_aoti(model, folder / "model.pt2") if backend == "aoti" else export_onnx(model, folder / "model.onnx")
            model = load_exported(path, backend=backend, precision=precision)
        self.backend = model.backend if isinstance(model, _ExportedModel) else "torch"
        if backend != "torch" and self.backend != backend:
            raise ValueError(f"backend={backend!r}, but the model given is already an exported {self.backend} model")
        if self.backend != "torch":
            if channels_last or compile or (precision != "fp32" and self.backend != "openvino"):
                options = "channels_last and compile are" if self.backend == "openvino" else "precision, channels_last and compile are"
                raise ValueError(f"the {self.backend} backend runs the exported graph as exported: {options} PyTorch options"
                                 + ("" if self.backend == "openvino" else "; for bf16 from an exported .onnx, use backend='openvino'"))
            if isinstance(model, OpenVinoModel) and model.precision != precision:
                raise ValueError(f"this OpenVINO model was compiled for precision={model.precision!r}, not {precision!r}: "
                                 f"load it with load_openvino(..., precision={precision!r})")
            frame_cache = 0  # the exported graph is one piece
        self.frame_cache = int(frame_cache)
        self._frames: collections.OrderedDict[bytes, tuple] = collections.OrderedDict()
        self.model = model.eval()
        self.threshold, self.top_k, self.precision = threshold, top_k, precision
        self.grasps_on_predicted_mask = bool(grasps_on_predicted_mask)
        self.channels_last = channels_last
        if channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        self.forward = torch.compile(self.model, dynamic=False) if compile else self.model
        # Build the tokenizer now (its import pulls in open_clip: ~2 s in a process that has not
        # built a PyTorch model), so the first question costs what any question costs.
        from .data.tokenizer import tokenize

        tokenize("warm-up", self.model.backbone.context_length)
        if getattr(self.model, "use_depth", False):
            from .data.ocid_vlg import normalise_depth  # noqa: F401

    @property
    def device(self) -> torch.device:
        if self.backend != "torch":
            return torch.device("cpu")
        return next(self.model.parameters()).device

    def _autocast(self):
        if self.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    @staticmethod
    def _sentences(text: str | list[str]) -> list[str]:
        sentences = [text] if isinstance(text, str) else list(text)
        if not sentences or not all(isinstance(s, str) and s.strip() for s in sentences):
            raise InputError(f"text must be a non-empty sentence or a list of them, got {text!r}")
        return sentences

    def _load_frame(self, image, depth=None, with_key: bool = False):
        """(RGB, depth in metres or None, the pixels' key if asked): read and checked, not yet letterboxed."""
        rgb = load_image(image)
        d = None
        if getattr(self.model, "use_depth", False):
            if depth is None:
                raise InputError(f"this {type(self.model).__name__} model fuses depth: pass depth=<path or array in metres>")
            d = load_depth(depth, rgb.shape[:2])
        elif depth is not None:
            load_depth(depth, rgb.shape[:2])  # still refuse a wrong file, but this model ignores depth
        if not with_key:
            return rgb, d, None
        key = hashlib.blake2b(f"{rgb.shape}".encode(), digest_size=16)
        key.update(rgb.tobytes())
        if d is not None:
            key.update(np.ascontiguousarray(d, dtype=np.float32).tobytes())
        return rgb, d, key.digest()

    def _frame_inputs(self, rgb: np.ndarray, d: np.ndarray | None):
        """(letterboxed image batch [+ depth], inverse letterbox matrix, (h, w))."""
        from .data.ocid_vlg import normalise_depth

        size = self.model.backbone.image_size
        pixels, inverse = letterbox_image(rgb, size)
        batch = {"image": torch.from_numpy(pixels)[None]}
        if d is not None:
            batch["depth"] = torch.from_numpy(normalise_depth(d, size, "depth"))[None]
        return batch, inverse, rgb.shape[:2]

    def prepare(self, image, text: str | list[str], depth=None):
        """(batch tensors, inverse letterbox matrix, sentences, (h, w) of the image)."""
        from .data.tokenizer import tokenize

        sentences = self._sentences(text)
        rgb, d, _ = self._load_frame(image, depth)
        batch, inverse, hw = self._frame_inputs(rgb, d)
        # one image (and depth) for all sentences: the models run its text-independent part once
        batch["tokens"] = tokenize(sentences, self.model.backbone.context_length)
        return batch, inverse, sentences, hw

    def _device_inputs(self, batch: dict[str, torch.Tensor]):
        dev = self.device
        image = batch["image"].to(dev)
        if self.channels_last:
            image = image.contiguous(memory_format=torch.channels_last)
        depth = batch.get("depth")
        return image, None if depth is None else depth.to(dev)

    @torch.inference_mode()
    def run(self, batch: dict[str, torch.Tensor], frame=None):
        image, depth = self._device_inputs(batch)
        with self._autocast():
            if frame is None:
                return self.forward(image, batch["tokens"].to(self.device), depth)
            return self.forward(image, batch["tokens"].to(self.device), depth, frame=frame)

    @torch.inference_mode()
    def _cached_frame(self, image, depth):
        """The frame's inputs and sentence-independent features, from the cache or computed."""
        rgb, d, key = self._load_frame(image, depth, with_key=True)
        hit = self._frames.get(key)
        if hit is not None:  # no letterbox, no depth normalisation, no encoder
            self._frames.move_to_end(key)
            return hit
        batch, inverse, hw = self._frame_inputs(rgb, d)
        image_t, depth_t = self._device_inputs(batch)
        with self._autocast():
            frame = self.model.encode_frame(image_t, depth_t)
        entry = (batch, inverse, hw, frame)
        self._frames[key] = entry
        while len(self._frames) > self.frame_cache:
            self._frames.popitem(last=False)
        return entry

    def __call__(self, image, text: str | list[str], depth=None) -> Prediction | list[Prediction]:
        if self.frame_cache <= 0:
            batch, inverse, sentences, hw = self.prepare(image, text, depth)
            results = self._predictions(self.run(batch), inverse, sentences, hw)
        else:
            from .data.tokenizer import tokenize

            sentences = self._sentences(text)
            batch, inverse, hw, frame = self._cached_frame(image, depth)
            batch = {**batch, "tokens": tokenize(sentences, self.model.backbone.context_length)}
            results = self._predictions(self.run(batch, frame), inverse, sentences, hw)
        return results[0] if isinstance(text, str) else results

    def predict_batch(self, requests: list[tuple[Any, str | list[str], Any]]) -> list[list[Prediction]]:
        """Several (image, sentences, depth) requests in one forward pass: every (image, sentence)
        pair is a row of the batch (what a server does with concurrent requests)."""
        prepared = [self.prepare(image, text, depth) for image, text, depth in requests]
        if len(prepared) == 1:  # one image: its text-independent part runs once for all sentences
            batch = prepared[0][0]
        else:
            rows = [len(sentences) for _, _, sentences, _ in prepared]
            batch = {k: torch.cat([b[k].expand(n, *b[k].shape[1:]) if k != "tokens" else b[k]
                                   for (b, _, _, _), n in zip(prepared, rows)]) for k in prepared[0][0]}
        out = self.run(batch)
        results, start = [], 0
        for _, inverse, sentences, hw in prepared:
            n = len(sentences)
            part = _slice_output(out, start, n) if len(prepared) > 1 else out
            results.append(self._predictions(part, inverse, sentences, hw))
            start += n
        return results

    def _predictions(self, out, inverse: np.ndarray, sentences: list[str], hw: tuple[int, int]) -> list[Prediction]:
        """One image's outputs (one row per sentence), warped back to its pixels and decoded."""
        task = self.model.task
        n, (h, w) = len(sentences), hw
        inv = torch.from_numpy(inverse)[None].expand(n, -1, -1)
        maps = torch.sigmoid(out.logits.float())  # mask; ETRG-B: its R affordance maps (no mask)
        back = unletterbox_maps(maps, inv, [(h, w)] * n)
        # the grasp maps are not returned, only their decoded grasps: decoding them from the
        # letterboxed maps skips 3 of their 4 full-frame warps
        grasp_maps = out.grasp.detach().float().cpu().numpy() if task == "rgs" else [None] * n
        results = []
        for s, m, g in zip(sentences, back, grasp_maps):
            m = m.astype(np.float32)
            if task == "rga":
                n_rot = m.shape[0]
                pred = Prediction(s, task, m.max(axis=0), self.threshold, affordance=m,
                                  affordance_angles=tuple(180.0 * r / n_rot for r in range(n_rot)))
            else:
                pred = Prediction(s, task, m[0], self.threshold)
                if task == "rgs":
                    on_mask = np.clip(m[0], 0.0, 1.0) if self.grasps_on_predicted_mask else None  # cubic warps overshoot
                    pred.grasps = decode_grasps_letterboxed(g, inverse, (h, w), top_n=self.top_k, quality_factor=on_mask)
            results.append(pred)
        return results


def _slice_output(out, start: int, n: int):
    """Rows start..start+n of a model output dataclass (every tensor field sliced)."""
    import dataclasses

    return dataclasses.replace(out, **{f.name: getattr(out, f.name)[start:start + n] for f in dataclasses.fields(out)
                                       if isinstance(getattr(out, f.name), torch.Tensor)})


def overlay_picture(rgb: np.ndarray, predictions: list[Prediction]) -> np.ndarray:
    """One panel per sentence: the mask, the grasps (ETRG-A) or the best affordance (ETRG-B), the
    sentence above; panels side by side."""
    from .visualise import draw_grasps, overlay

    panels = []
    for pred in predictions:
        pic = overlay(rgb, pred.mask, (230, 40, 40))
        if pred.grasps:
            pic = draw_grasps(pic, np.stack([g.as_array() for g in pred.grasps]), colour=(255, 255, 0), jaw_colour=(255, 0, 255))
        if pred.affordance is not None:
            heat = (pred.affordance.max(axis=0).clip(0, 1) * 255).astype(np.uint8)
            heat = cv2.cvtColor(cv2.applyColorMap(heat, cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB)
            pic = cv2.addWeighted(pic, 0.55, heat, 0.45, 0)
            best = pred.best_affordance
            g = np.array([[best["x"], best["y"], best["angle"], 24.0, 10.0]])
            pic = draw_grasps(pic, g, colour=(255, 255, 255), jaw_colour=(255, 0, 255))
        header = np.full((28, pic.shape[1], 3), 255, np.uint8)
        label = f"{pred.text}  ({pred.score:.2f})"
        cv2.putText(header, label[:90], (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        panels.append(np.concatenate([header, pic], axis=0))
    return np.concatenate(panels, axis=1)
