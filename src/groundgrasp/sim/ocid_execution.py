"""Grasp rectangles of the synthetic OCID-VLG, tried by the simulator's gripper.

A test scene is replayed exactly (the generator's own seeded physics, so its camera images equal
the files on disk), its objects are placed at the same poses in a `GraspEnv`, and an image-space
rectangle seen by the angled RGB-D camera becomes a gripper pose:

- centre: the pixel's depth (the dataset's depth map, as a robot would read it) back-projected
  through the camera's intrinsics and pose to a 3-D point;
- where that surface faces sideways (a tall object seen from the side), the point is moved away
  from the camera by half the object's width (the rectangle's, less a clearance): its axis lies there;
- closing axis: the two jaw-tip pixels (centre +/- half the rectangle's width along its angle)
  back-projected onto the horizontal plane through that point (parallel to the table), so the
  axis is the rectangle's, seen from above;
- height: the fingertips close `GRASP_DEPTH` below the seen surface, at least `Z_MIN` above
  the table (GraspEnv's own convention).

The gripper opens fully whatever the rectangle's width (a parallel-jaw gripper of 11 cm); the
rectangle's metric width is reported. A grasp succeeds when the lifted object is the referred
one. Grasps that cannot be executed (no depth at the centre, outside the workspace) count as
failures with their reason, never as errors.
"""

from __future__ import annotations

import json
import math
import re
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..data.generation import GENERATION_RECORD, render_visible_scene
from ..data.synthetic_ocid import GENERATOR_VERSION, MIN_VISIBLE_PIXELS, OCID_CAMERA
from .grasping import GRASP_DEPTH, Z_MIN, Grasp, GraspEnv
from .scene import Camera

_INDEX = re.compile(r"result_(\d+)\.png$")
REPLAY_TOLERANCE = 0.995  # the replayed camera image must equal the file on this fraction of pixels


class ReplayError(RuntimeError):
    """A dataset scene cannot be replayed (not a synthetic set, other generator, moved objects)."""


@dataclass
class ReplayedScene:
    index: int
    placements: list[tuple]  # (CatalogueItem, colour, position, quaternion), object i = instance id i+1
    rgb: np.ndarray  # the camera image of the replay (equal to the dataset's file)


def _camera_axes(cam: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Right, up and forward unit vectors of `cam` in world coordinates (pybullet's view matrix)."""
    eye, target = np.asarray(cam.eye, float), np.asarray(cam.target, float)
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    return right, np.cross(right, forward), forward


def pixel_ray(cam: Camera, u: float, v: float) -> np.ndarray:
    """World direction through pixel (u = column, v = row; pixel centres at +0.5), scaled so that
    its component along the optical axis is 1: point = eye + depth * ray for a z-buffer depth."""
    right, up, forward = _camera_axes(cam)
    t = math.tan(math.radians(cam.fov) / 2)
    x = (2 * u / cam.width - 1) * t * cam.width / cam.height
    y = (1 - 2 * v / cam.height) * t
    return forward + x * right + y * up


def back_project(cam: Camera, u: float, v: float, depth: float) -> np.ndarray:
    return np.asarray(cam.eye, float) + depth * pixel_ray(cam, u, v)


def on_plane(cam: Camera, u: float, v: float, z: float) -> np.ndarray | None:
    """Where the ray through (u, v) meets the horizontal plane at height z (None: it does not)."""
    ray = pixel_ray(cam, u, v)
    eye = np.asarray(cam.eye, float)
    if abs(ray[2]) < 1e-9:
        return None
    s = (z - eye[2]) / ray[2]
    return eye + s * ray if s > 0 else None


@dataclass
class ExecutablePose:
    grasp: Grasp | None  # None: it could not be made into a pose (see reason)
    width_m: float = float("nan")  # the rectangle's width on the grasp plane
    reason: str = ""


def rectangle_to_grasp(rect: Sequence[float], depth_m: np.ndarray, cam: Camera = OCID_CAMERA) -> ExecutablePose:
    """An image rectangle (x, y, angle in degrees, width, height; original pixels) -> a gripper pose."""
    x, y, angle, width = (float(v) for v in rect[:4])
    if not all(map(math.isfinite, (x, y, angle, width))):
        return ExecutablePose(None, reason="rectangle is not finite")
    h, w = depth_m.shape
    col, row = int(math.floor(x)), int(math.floor(y))
    if not (0 <= col < w and 0 <= row < h):
        return ExecutablePose(None, reason="centre outside the image")
    d = float(depth_m[row, col])
    if not d > 0:  # no return there: the median of the valid depth around it
        win = depth_m[max(row - 2, 0): row + 3, max(col - 2, 0): col + 3]
        valid = win[win > 0]
        if not len(valid):
            return ExecutablePose(None, reason="no depth at the grasp centre")
        d = float(np.median(valid))
    centre = back_project(cam, x, y, d)
    a = math.radians(angle)
    closing = np.array([math.cos(a), -math.sin(a)])  # image x right, y down (grasp.py's convention)
    tips = [on_plane(cam, *(np.array([x, y]) + s * width / 2 * closing), centre[2]) for s in (-1, 1)]
    if tips[0] is None or tips[1] is None:
        return ExecutablePose(None, reason="jaw axis does not meet the grasp plane")
    axis = tips[1] - tips[0]
    width_m = float(np.linalg.norm(axis[:2]))
    if _side_surface(depth_m, cam, col, row, d):
        # the camera sees the object's side: its axis lies behind that surface, away from the camera
        view = centre[:2] - np.asarray(cam.eye[:2], float)
        if np.linalg.norm(view) > 1e-6:
            inward = float(np.clip(0.5 * width_m - SIDE_CLEARANCE_M, 0.0, MAX_SIDE_PUSH_M))
            centre[:2] += inward * view / np.linalg.norm(view)
    theta = math.atan2(axis[1], axis[0]) % math.pi
    z = max(float(centre[2]) - GRASP_DEPTH, Z_MIN)
    return ExecutablePose(Grasp(float(centre[0]), float(centre[1]), z, theta), width_m)


SIDE_CLEARANCE_M = 0.01  # the rectangle's opening exceeds the object's width by about this on each side
MAX_SIDE_PUSH_M = 0.045


def _side_surface(depth_m: np.ndarray, cam: Camera, col: int, row: int, d: float, k: int = 3) -> bool:
    """Whether the surface seen at (col, row) faces sideways (a plane fitted to its back-projected
    neighbourhood is closer to vertical than to horizontal) rather than up."""
    h, w = depth_m.shape
    pts = []
    for r in range(max(row - k, 0), min(row + k + 1, h)):
        for c in range(max(col - k, 0), min(col + k + 1, w)):
            z = float(depth_m[r, c])
            if z > 0 and abs(z - d) < 0.03:  # the same surface, not the table behind an edge
                pts.append(back_project(cam, c + 0.5, r + 0.5, z))
    if len(pts) < 6:
        return False
    pts = np.asarray(pts)
    normal = np.linalg.svd(pts - pts.mean(0), full_matrices=False)[2][-1]
    return abs(float(normal[2])) < math.cos(math.radians(45))


class OCIDSceneReplay:
    """Rebuild the scenes of a synthetic OCID-VLG set from its generation record."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        record = self.root / GENERATION_RECORD
        if not record.is_file():
            raise ReplayError(f"{record} not found: only a synthetic OCID-VLG made by groundgrasp "
                              "(python -m groundgrasp.data.synthetic_ocid) can be replayed in the simulator")
        self.settings = json.loads(record.read_text())
        if self.settings.get("generator_version") != GENERATOR_VERSION:
            raise ReplayError(f"{record}: generator_version {self.settings.get('generator_version')}, this code replays "
                              f"version {GENERATOR_VERSION}; regenerate the dataset (delete {self.root})")
        self._cache: dict[int, ReplayedScene] = {}

    @staticmethod
    def scene_index(image_filename: str) -> int:
        m = _INDEX.search(str(image_filename).split(",", 1)[-1].strip())
        if not m:
            raise ReplayError(f"image_filename {image_filename!r} is not a synthetic scene ('...,result_<index>.png')")
        return int(m.group(1))

    def scene(self, image_filename: str) -> ReplayedScene:
        index = self.scene_index(image_filename)
        if index not in self._cache:
            s = self.settings
            rendered = render_visible_scene(int(s["seed"]), index, int(s["min_objects"]), int(s["max_objects"]),
                                            OCID_CAMERA, MIN_VISIBLE_PIXELS)
            if rendered is None:
                raise ReplayError(f"scene {index} of {self.root} did not replay (occluded on every try)")
            self._check(image_filename, rendered.rgb)
            poses = generation_world().poses()  # the generator's world holds the scene just replayed
            self._cache[index] = ReplayedScene(index, [(o.item, o.colour, *pose) for o, pose in zip(rendered.objects, poses)],
                                               rendered.rgb)
        return self._cache[index]

    def _check(self, image_filename: str, rgb: np.ndarray) -> None:
        import cv2

        seq, img = (part.strip() for part in str(image_filename).split(",", 1))
        path = self.root / seq / "rgb" / img
        disk = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if disk is None:
            raise ReplayError(f"{path} is missing or unreadable")
        same = float(np.mean(np.all(cv2.cvtColor(disk, cv2.COLOR_BGR2RGB) == rgb, axis=-1)))
        if same < REPLAY_TOLERANCE:
            raise ReplayError(f"the replayed scene differs from {path} ({100 * (1 - same):.1f}% of pixels): "
                              "the dataset was made by other code or edited; regenerate it")


def generation_world():
    from ..data import generation

    return generation._WORLD


@dataclass
class Attempt:
    success: bool  # the referred object was lifted
    reason: str  # GraspEnv's reason, or why the rectangle could not be executed
    lifted_other: bool = False  # something else was lifted
    width_m: float = float("nan")
    detail: str = ""


class OCIDGraspExecutor:
    """Tries rectangles on replayed scenes; each attempt starts from the scene as replayed."""

    def __init__(self, root: str | Path):
        self.replay = OCIDSceneReplay(root)
        self.env = GraspEnv(seed=0)
        self._placed: tuple[int, int] | None = None

    def close(self) -> None:
        self.env.close()

    def __enter__(self) -> OCIDGraspExecutor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def attempt(self, image_filename: str, target_id: int, rect: Sequence[float] | None, depth_m: np.ndarray) -> Attempt:
        """Try `rect` (original pixels) on the scene of `image_filename`; `target_id` is the
        referred instance id (the sample's `answer`). `rect=None`: no grasp was predicted."""
        if rect is None:
            return Attempt(False, "no grasp predicted")
        pose = rectangle_to_grasp(rect, depth_m)
        if pose.grasp is None:
            return Attempt(False, pose.reason)
        scene = self.replay.scene(image_filename)
        self.env.place_scene(scene.placements)  # fresh for every attempt
        try:
            grasp = self.env.check_grasp(pose.grasp)
        except ValueError as e:
            return Attempt(False, "outside the workspace", width_m=pose.width_m, detail=str(e))
        result = self.env.step(grasp)
        target = int(target_id) - 1
        ok = result.success and result.lifted == target
        return Attempt(ok, result.reason if ok or not result.success else "lifted another object",
                       lifted_other=result.success and result.lifted != target, width_m=pose.width_m)


@dataclass
class ExecutionReport:
    """Executed success of three grasp sources on the same samples, and how J@1 agrees."""

    samples: int
    success: dict[str, float]  # source -> success rate (%)
    reasons: dict[str, dict[str, int]]  # source -> failure reason -> count
    confusion: dict[str, int] = field(default_factory=dict)  # model: J@1 hit/miss x executed success/failure
    ground_truth_rectangles: int = 0

    def to_dict(self) -> dict:
        return asdict(self)

    def format(self) -> str:
        lines = [f"Executed in the simulator ({self.samples} samples):", "| grasp | success |", "|---|---|"]
        for k, v in self.success.items():
            lines.append(f"| {k} | {v:.1f}% |")
        if self.confusion:
            c = self.confusion
            lines += ["", "model top-1: J@1 against execution", "| | executed: success | executed: failure |", "|---|---|---|",
                      f"| J@1 hit | {c['hit_success']} | {c['hit_failure']} |",
                      f"| J@1 miss | {c['miss_success']} | {c['miss_failure']} |"]
        for k, r in self.reasons.items():
            if r:
                lines.append(f"{k} failures: " + ", ".join(f"{n} {why}" for why, n in sorted(r.items(), key=lambda kv: -kv[1])))
        return "\n".join(lines)


def summarise(attempts: dict[str, list[Attempt]], j_at_1: Sequence[bool] | None = None, gt_rectangles: int = 0) -> ExecutionReport:
    n = len(next(iter(attempts.values()))) if attempts else 0
    success = {k: 100.0 * sum(a.success for a in v) / max(len(v), 1) for k, v in attempts.items()}
    reasons = {k: dict(Counter(a.reason for a in v if not a.success)) for k, v in attempts.items()}
    confusion = {}
    if j_at_1 is not None and "model top-1" in attempts:
        pairs = list(zip(j_at_1, (a.success for a in attempts["model top-1"])))
        confusion = {"hit_success": sum(h and s for h, s in pairs), "hit_failure": sum(h and not s for h, s in pairs),
                     "miss_success": sum(s and not h for h, s in pairs), "miss_failure": sum(not h and not s for h, s in pairs)}
    return ExecutionReport(n, success, reasons, confusion, gt_rectangles)


def evaluate_executed(module, dataset, max_samples: int | None = None, seed: int = 0, batch_size: int = 8,
                      progress: bool = False) -> ExecutionReport:
    """ETRG-A on `dataset` (an OCIDVLGDataset of a synthetic set): the model's top-1 grasp, the
    ground-truth rectangles of every referred object (each one tried) and a random-object
    baseline (one ground-truth rectangle of an object of the scene drawn at random), all
    executed; with the model's J@1 per sample for the confusion table."""
    import torch
    from torch.utils.data import DataLoader, Subset

    from ..data.ocid_vlg import collate, read_depth
    from ..grasp import jacquard_hit

    rng = np.random.default_rng([seed, 4242])
    n = len(dataset) if max_samples is None else min(int(max_samples), len(dataset))
    chosen = np.sort(rng.choice(len(dataset), size=n, replace=False)) if n < len(dataset) else np.arange(n)
    by_scene: dict[str, dict[int, np.ndarray]] = {}  # image -> instance id -> its rectangles
    for item, rects in zip(dataset.samples, dataset.rectangles):
        by_scene.setdefault(str(item["image_filename"]), {})[int(item["answer"])] = rects
    attempts: dict[str, list[Attempt]] = {"ground truth": [], "model top-1": [], "random object": []}
    hits: list[bool] = []
    module.eval()
    loader = DataLoader(Subset(dataset, chosen.tolist()), batch_size=batch_size, collate_fn=collate)
    depth_cache: dict[str, np.ndarray] = {}
    tried_objects: set[tuple[str, int]] = set()
    with OCIDGraspExecutor(dataset.root) as ex, torch.no_grad():
        for batch in loader:
            out = module(batch)
            preds = module.predicted_grasps(batch, out, 1)
            for k, idx in enumerate(batch["index"]):
                item = dataset.samples[int(idx)]
                image = str(item["image_filename"])
                target = int(item["answer"])
                if image not in depth_cache:
                    depth_cache = {image: read_depth(dataset.paths(int(idx))["depth"])}  # scenes come in order
                depth = depth_cache[image]
                top = preds[k][0].as_array() if preds[k] else None
                attempts["model top-1"].append(ex.attempt(image, target, top, depth))
                hits.append(bool(top is not None and jacquard_hit(top[None], dataset.rectangles[int(idx)])))
                objects = by_scene[image]
                other = sorted(objects)[int(rng.integers(len(objects)))]
                attempts["random object"].append(ex.attempt(image, target, objects[other][0], depth))
                if (image, target) not in tried_objects:
                    tried_objects.add((image, target))
                    attempts["ground truth"] += [ex.attempt(image, target, r, depth) for r in dataset.rectangles[int(idx)]]
            if progress:
                print(f"  executed {len(hits)}/{n} samples", flush=True)
    report = summarise(attempts, hits, len(attempts["ground truth"]))
    report.samples = n
    return report
