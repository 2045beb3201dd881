"""OCID-VLG read straight from its released layout (real or synthetic), no conversion step.

    <root>/OCID_sub_class_dict.py                          class dictionary (read as data, never imported)
    <root>/<seq>/rgb/<img>.png                             640x480 RGB
    <root>/<seq>/depth/<img>.png                           uint16 depth in millimetres (0: no return)
    <root>/<seq>/seg_mask_instances_combi/<img>.png        instance ids
    <root>/refer/<version>/{train,val,test}_expressions.json   {"data": [sample, ...]}

A sample: image_filename "<seq>,<img>", box [x, y, w, h], grasps (M x 4 corner points), answer
(the target's id in the instance mask), target (instance name), question (the sentence),
program, question_index.

Image, depth, mask and grasp maps are letterboxed together. Depth handling (the release's):
metres, letterboxed with linear interpolation, then 1 - d / max(d) per image, so padding and
pixels with no return (0) become 1 and NaN pixels become 0. A depth map that is all zero or all
NaN is refused. Grasps of zero width or height are dropped (they cannot be drawn or scored) and
counted in a warning naming the samples; a sample left with no grasp, or a grasp that is not
four (x, y) corners, is an error.
"""

from __future__ import annotations

import ast
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ..grasp import MAP_SIGMA, rectangles_from_corners, render_grasp_maps
from .letterbox import letterbox_image, letterbox_mask, letterbox_matrix
from .refer import DatasetError, read_image
from .tokenizer import tokenize

log = logging.getLogger(__name__)

VERSIONS = ("multiple", "unique", "novel-instances", "novel-classes")
SPLITS = ("train", "val", "test")
CLASS_DICT_FILE = "OCID_sub_class_dict.py"
HOW_TO_GET = (
    "Download OCID-VLG (github.com/gtziafas/OCID-VLG: the OCID-VLG archive with the OCID scenes and "
    "refer/<version>/*_expressions.json) and unpack it so that {root} holds OCID_sub_class_dict.py, the scene "
    "folders and refer/. See data/README.md. For the synthetic stand-in use data=synthetic_ocid_vlg."
)


def read_class_dict(path: Path) -> dict[str, dict]:
    """The literal dictionaries of OCID_sub_class_dict.py (cnames, subnames, sub_to_class...),
    parsed with `ast`: the file is data, and executing a downloaded module is not needed."""
    try:
        tree = ast.parse(path.read_text(), filename=str(path))
    except (OSError, SyntaxError) as e:
        raise DatasetError(f"cannot read the OCID-VLG class dictionary {path}: {e}") from e
    out = {}
    for node in tree.body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            try:
                out[node.targets[0].id] = ast.literal_eval(node.value)
            except ValueError:
                continue  # e.g. `colors = {... np.array(...)}`: not needed here
    if "subnames" not in out:
        raise DatasetError(f"{path} defines no `subnames` dictionary (instance name -> index)")
    return out


def read_depth(path: Path) -> np.ndarray:
    """Depth in metres from a uint16 millimetre PNG (or a float image already in metres)."""
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None:
        why = "does not exist" if not path.exists() else "is unreadable or not an image"
        raise DatasetError(f"depth image {path} {why}")
    if d.ndim == 3:
        raise DatasetError(f"depth image {path} has {d.shape[2]} channels; expected a single-channel uint16 (mm) image")
    return d.astype(np.float32) / 1000.0 if d.dtype == np.uint16 else d.astype(np.float32)


def normalise_depth(depth_m: np.ndarray, size: int, where: str) -> np.ndarray:
    """Letterbox metres, then 1 - d / max(d) (padding and zeros -> 1, NaN -> 0). (1, S, S) float32."""
    finite = np.isfinite(depth_m)
    if not finite.any() or not (depth_m[finite] > 0).any():
        raise DatasetError(f"{where}: the depth map is all zero or NaN (no sensor return at all)")
    fwd, _ = letterbox_matrix(depth_m.shape[0], depth_m.shape[1], size)
    nan = ~finite
    d = cv2.warpAffine(np.where(nan, 0, depth_m).astype(np.float32), fwd, (size, size), flags=cv2.INTER_LINEAR, borderValue=0.0)
    out = 1.0 - d / (float(d.max()) + 1e-5)
    if nan.any():
        out[cv2.warpAffine(nan.astype(np.uint8), fwd, (size, size), flags=cv2.INTER_NEAREST, borderValue=0) > 0] = 0.0
    return out[None].astype(np.float32)


def letterbox_grasp_maps(rects: np.ndarray, height: int, width: int, size: int) -> np.ndarray:
    """(4, S, S) training maps of (M, 5) rectangles given in an (height, width) image's pixels.

    Drawn directly in the letterboxed frame (rectangles and σ scaled, width values kept in
    original pixels): the release draws at the original size and warps the maps, which gives
    the same maps up to resampling (tests/test_etrg.py), drawn on S x S pixels instead of 640 x 480."""
    fwd, _ = letterbox_matrix(height, width, size)
    scale = fwd[0, 0]
    framed = np.asarray(rects, dtype=np.float64).reshape(-1, 5).copy()
    framed[:, 0] = framed[:, 0] * scale + fwd[0, 2]
    framed[:, 1] = framed[:, 1] * scale + fwd[1, 2]
    framed[:, 3:5] *= scale
    return render_grasp_maps(framed, size, size, sigma=MAP_SIGMA * scale, opening_px=np.asarray(rects)[:, 3])


def letterbox_instances(instances: np.ndarray, size: int) -> np.ndarray:
    """Instance ids letterboxed by nearest neighbour, in their own dtype: `instance_mask(result, id)`
    is `letterbox_mask(full-size == id)` pixel for pixel (the same source pixel is sampled)."""
    fwd, _ = letterbox_matrix(instances.shape[0], instances.shape[1], size)

    def warp(plane: np.ndarray) -> np.ndarray:  # single-channel uint8, as letterbox_mask warps
        return cv2.warpAffine(plane, fwd, (size, size), flags=cv2.INTER_NEAREST, borderValue=0)

    if instances.dtype == np.uint8:
        return warp(instances)
    # OpenCV's nearest-neighbour warp of 16-bit images samples other source pixels than its 8-bit
    # one when upscaling (measured), so wider ids are warped byte by byte on the 8-bit path
    ids = instances.astype(np.uint16)
    return warp((ids >> 8).astype(np.uint8)).astype(np.uint16) << 8 | warp((ids & 0xFF).astype(np.uint8))


def instance_mask(boxed: np.ndarray, instance_id: int, size: tuple[int, int]) -> np.ndarray:
    """The (S, S) bool mask of one id in `letterbox_instances` output of an (h, w) frame. The padding
    is filled with 0, so for id 0 (OCID's background) it is cut back to the frame's own pixels."""
    mask = boxed == instance_id
    if instance_id == 0:
        mask &= letterbox_mask(np.ones(size, np.uint8), boxed.shape[0]).astype(bool)
    return mask


@dataclass
class DecodedFrame:
    """A frame as the model sees it, shared by all its sentences. Training keeps these in memory
    up to `data.decode_cache_mb` (reading the three PNGs was ~8 of the ~10 ms of an item: 0.11 s
    of an ETRG-A quickstart's bf16 step of 0.49 s, benchmarks/bench_training_step_levers.py);
    evaluation reads from disk, since it also needs the full-size mask. With data loader workers
    each worker keeps its own."""

    image: np.ndarray  # (3, S, S) float32, letterboxed and normalised
    inverse: np.ndarray  # letterbox inverse affine
    instances: np.ndarray  # (S, S) letterboxed instance ids
    ids: frozenset[int]  # the ids present in the full-size mask
    size: tuple[int, int]  # the original (h, w)
    depth: np.ndarray | None  # (1, S, S) float32, normalised

    @property
    def nbytes(self) -> int:
        return self.image.nbytes + self.instances.nbytes + (0 if self.depth is None else self.depth.nbytes)


class OCIDVLGDataset(Dataset):
    """One item per sentence (OCID-VLG samples are sentences); rectangles kept in original pixels."""

    def __init__(self, root: str | Path, version: str = "multiple", split: str = "train", image_size: int = 416,
                 context_length: int = 20, train: bool = False, with_depth: bool = True, decode_cache_mb: float = 0):
        self.root = Path(root)
        if not decode_cache_mb >= 0:
            raise DatasetError(f"data.decode_cache_mb must be >= 0 (0: off), got {decode_cache_mb!r}")
        # training frames kept decoded and letterboxed, up to this budget (see DecodedFrame)
        self.decode_cache_bytes = int(decode_cache_mb * 2**20) if train else 0
        self._frames: dict[str, DecodedFrame] = {}
        self._frames_bytes = 0
        if version not in VERSIONS:
            raise DatasetError(f"unknown OCID-VLG version {version!r}; choose one of {list(VERSIONS)}")
        if split not in SPLITS:
            raise DatasetError(f"unknown OCID-VLG split {split!r}; choose one of {list(SPLITS)}")
        self.version, self.split, self.train, self.with_depth = version, split, train, with_depth
        self.image_size, self.context_length = image_size, context_length
        ann = self.root / "refer" / version / f"{split}_expressions.json"
        class_file = self.root / CLASS_DICT_FILE
        for f in (ann, class_file):
            if not f.is_file():
                raise DatasetError(f"OCID-VLG: missing {f}. " + HOW_TO_GET.format(root=self.root))
        self.classes = read_class_dict(class_file)
        try:
            data = json.loads(ann.read_text())
        except json.JSONDecodeError as e:
            raise DatasetError(f"{ann} is not valid JSON: {e}") from e
        items = data.get("data") if isinstance(data, dict) else None
        if not isinstance(items, list):
            raise DatasetError(f"{ann}: expected an object with a 'data' list of samples")
        if not items:
            raise DatasetError(f"{ann} holds no samples")
        self.samples: list[dict[str, Any]] = []
        self.rectangles: list[np.ndarray] = []
        dropped: list[str] = []
        for n, item in enumerate(items):
            where = self._where(ann, item, n)
            for key in ("image_filename", "grasps", "answer", "question"):
                if key not in item:
                    raise DatasetError(f"{where}: no '{key}' field")
            if "," not in str(item["image_filename"]):
                raise DatasetError(f"{where}: image_filename {item['image_filename']!r} is not '<seq>,<img>'")
            if not str(item["question"]).strip():
                raise DatasetError(f"{where}: empty question")
            rects = self._rectangles(item["grasps"], where)
            good = (rects[:, 3] > 0) & (rects[:, 4] > 0)
            if not good.all():
                dropped.append(f"{where} ({int((~good).sum())} of {len(rects)})")
                rects = rects[good]
            if len(rects) == 0:
                raise DatasetError(f"{where}: no grasp with non-zero width and height")
            self.samples.append(item)
            self.rectangles.append(rects)
        if dropped:
            log.warning("OCID-VLG %s/%s: dropped zero-size grasps in %d samples: %s%s", version, split, len(dropped),
                        "; ".join(dropped[:5]), " ..." if len(dropped) > 5 else "")
        self.dropped_grasps = dropped

    @staticmethod
    def _where(ann: Path, item: dict, n: int) -> str:
        q = item.get("question_index", n) if isinstance(item, dict) else n
        return f"{ann.name} sample {n} (question_index {q})"

    @staticmethod
    def _rectangles(grasps, where: str) -> np.ndarray:
        if not isinstance(grasps, list) or not grasps:
            raise DatasetError(f"{where}: no grasps (expected a list of grasps, each four [x, y] corners)")
        for k, g in enumerate(grasps):
            if not isinstance(g, list | tuple) or len(g) != 4 or any(not isinstance(p, list | tuple) or len(p) != 2 for p in g):
                n = len(g) if isinstance(g, list | tuple) else "no"
                raise DatasetError(f"{where}: grasp {k} has {n} corners; each grasp must be four [x, y] corners")
        corners = np.asarray(grasps, dtype=np.float64)
        if not np.isfinite(corners).all():
            raise DatasetError(f"{where}: a grasp corner is not a finite number")
        return rectangles_from_corners(corners)

    def __len__(self) -> int:
        return len(self.samples)

    def paths(self, index: int) -> dict[str, Path]:
        seq, img = str(self.samples[index]["image_filename"]).split(",", 1)
        base = self.root / seq.strip()
        img = img.strip()
        return {"rgb": base / "rgb" / img, "depth": base / "depth" / img, "mask": base / "seg_mask_instances_combi" / img}

    def _read_frame(self, index: int, where: str) -> tuple[DecodedFrame, np.ndarray]:
        """Read and letterbox a sample's frame from disk: the frame, and its full-size instance ids."""
        paths = self.paths(index)
        rgb = read_image(paths["rgb"])
        h, w = rgb.shape[:2]
        instances = cv2.imread(str(paths["mask"]), cv2.IMREAD_UNCHANGED)
        if instances is None:
            raise DatasetError(f"{where}: instance mask {paths['mask']} is missing or unreadable")
        if instances.ndim == 3:
            instances = np.ascontiguousarray(instances[..., 0])
        if instances.shape != (h, w):
            raise DatasetError(f"{where}: instance mask {paths['mask']} is {instances.shape[::-1]}, its RGB is {(w, h)}")
        image, inverse = letterbox_image(rgb, self.image_size)
        depth = None
        if self.with_depth:
            depth_m = read_depth(paths["depth"])
            if depth_m.shape != (h, w):
                raise DatasetError(f"{where}: depth {paths['depth']} is {depth_m.shape[::-1]}, its RGB {paths['rgb']} is {(w, h)}")
            depth = normalise_depth(depth_m, self.image_size, where)
        frame = DecodedFrame(image, inverse, letterbox_instances(instances, self.image_size),
                             frozenset(np.unique(instances).tolist()), (h, w), depth)
        return frame, instances

    def __getitem__(self, index: int) -> dict[str, Any]:
        item = self.samples[index]
        where = f"OCID-VLG {self.version}/{self.split} sample {index} (question_index {item.get('question_index')})"
        key = str(self.paths(index)["rgb"])  # also the frame cache's key
        frame = self._frames.get(key) if self.train else None
        instances = None
        if frame is None:
            frame, instances = self._read_frame(index, where)
            if self.train and self._frames_bytes + frame.nbytes <= self.decode_cache_bytes:
                self._frames[key] = frame
                self._frames_bytes += frame.nbytes
        answer = int(item["answer"])
        if answer not in frame.ids:
            raise DatasetError(f"{where}: the instance mask {self.paths(index)['mask']} has no pixel with the referred id {item['answer']}")
        h, w = frame.size
        maps = letterbox_grasp_maps(self.rectangles[index], h, w, self.image_size)
        kept = self._frames.get(key) is frame  # a kept frame's arrays are copied: it stays as read
        out = {
            "image": torch.from_numpy(frame.image.copy() if kept else frame.image),
            "tokens": tokenize(str(item["question"]), self.context_length),
            "mask": torch.from_numpy(instance_mask(frame.instances, answer, frame.size)).float()[None],
            "grasp_maps": torch.from_numpy(maps),
            "sentence": str(item["question"]),
            "index": index,
            "image_path": key,
        }
        if frame.depth is not None:
            out["depth"] = torch.from_numpy(frame.depth.copy() if kept else frame.depth)
        if not self.train:
            out["orig_mask"] = torch.from_numpy((instances == answer).astype(np.uint8))
            out["grasps"] = torch.from_numpy(self.rectangles[index])
            out["inverse_affine"] = torch.from_numpy(frame.inverse)
        return out


def collate(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack tensors of one shape; keep per-sample lists of the rest (masks, rectangles, text)."""
    out: dict[str, Any] = {}
    for k in items[0]:
        vals = [it[k] for it in items]
        out[k] = torch.stack(vals) if k not in ("orig_mask", "grasps") and isinstance(vals[0], torch.Tensor) else vals
    return out

