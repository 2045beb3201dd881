"""4-DoF grasp rectangles: conversion from OCID-VLG corner points, training maps, decoding, IoU.

Conventions (the release's, which follow OCID-Grasp and CROG):

- A rectangle is (centre x, centre y, angle θ in degrees, width, height) in image pixels. The
  width is the gripper's opening (the closing direction), the height the jaw size.
- From corners p1..p4: centre = (p1 + p3) / 2, width = |p1 - p4|, height = |p1 - p2|, θ the
  angle of p4 - p1 folded into (-90, 90], counter-clockwise positive on screen (y down).
- Training maps (at the image's own size): each rectangle filled at half its width and full
  height; quality = Gaussian blur (σ=3) of the fill; width = clip(w, 0, 100) / 100, blurred; the
  angle as sin 2θ / cos 2θ (background sin 0, cos 1).
- Decoding: local maxima of the quality map (pixels equal to the maximum of their
  (2·min_distance+1)² neighbourhood, strictly above the threshold, outside a min_distance
  border, at least min_distance apart), best first; θ = ½ atan2(sin, cos); width = 100·w px;
  height fixed (20 px).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from .data.letterbox import unletterbox_at

WIDTH_SCALE = 100.0  # px: width maps hold clip(w, 0, 100) / 100
GRASP_HEIGHT = 20.0  # px: the height given to decoded grasps (the maps do not predict it)
MAP_SIGMA = 3.0
MAP_NAMES = ("quality", "sin", "cos", "width")


@dataclass(frozen=True)
class GraspRectangle:
    """An oriented grasp rectangle in image pixels; `score` is the decoded quality (if any)."""

    x: float
    y: float
    angle: float  # degrees, (-90, 90], counter-clockwise on screen
    width: float  # gripper opening, along the angle
    height: float  # jaw size, across it
    score: float | None = None

    @classmethod
    def from_corners(cls, corners) -> GraspRectangle:
        return cls(*rectangles_from_corners(np.asarray(corners, dtype=np.float64)[None])[0])

    def corners(self) -> np.ndarray:
        """(4, 2) corners p1..p4 in the dataset's order: p1->p4 spans the width, p1->p2 the height."""
        return rectangle_corners(np.array([[self.x, self.y, self.angle, self.width, self.height]]))[0]

    def as_array(self) -> np.ndarray:
        return np.array([self.x, self.y, self.angle, self.width, self.height], dtype=np.float64)

    def to_dict(self) -> dict[str, float]:
        d = {"x": self.x, "y": self.y, "angle": self.angle, "width": self.width, "height": self.height}
        if self.score is not None:
            d["score"] = self.score
        return d


def fold_angle(deg):
    """Fold angles in degrees into (-90, 90] (a grasp and its 180° turn are the same grasp)."""
    a = np.mod(np.asarray(deg, dtype=np.float64) + 90.0, 180.0) - 90.0
    return np.where(a == -90.0, 90.0, a)


def angle_difference(a, b):
    """Smallest difference between two grasp angles in degrees, modulo 180: in [0, 90]."""
    d = np.abs(np.mod(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64), 180.0))
    return np.minimum(d, 180.0 - d)


def rectangles_from_corners(corners: np.ndarray) -> np.ndarray:
    """(M, 4, 2) corner points -> (M, 5) rows of (x, y, angle, width, height)."""
    corners = np.asarray(corners, dtype=np.float64)
    if corners.ndim != 3 or corners.shape[1:] != (4, 2):
        raise ValueError(f"grasp corners must have shape (M, 4, 2), got {corners.shape}")
    p1, p2, p3, p4 = corners[:, 0], corners[:, 1], corners[:, 2], corners[:, 3]
    centre = (p1 + p3) / 2
    width = np.linalg.norm(p1 - p4, axis=1)
    height = np.linalg.norm(p1 - p2, axis=1)
    theta = np.degrees(np.arctan2(p4[:, 0] - p1[:, 0], p4[:, 1] - p1[:, 1]))
    theta = np.where(theta > 0, theta - 90.0, theta + 90.0)
    return np.stack([centre[:, 0], centre[:, 1], theta, width, height], axis=1)


def rectangle_corners(rects: np.ndarray) -> np.ndarray:
    """(M, 5) rectangles -> (M, 4, 2) corners p1..p4 (inverse of rectangles_from_corners)."""
    rects = np.asarray(rects, dtype=np.float64).reshape(-1, 5)
    x, y, theta, w, h = (rects[:, i] for i in range(5))
    t = np.radians(theta)
    u = np.stack([np.cos(t), -np.sin(t)], axis=1)  # width direction (y points down on screen)
    v = np.stack([np.sin(t), np.cos(t)], axis=1)  # height direction
    c = np.stack([x, y], axis=1)
    p1 = c - u * (w / 2)[:, None] - v * (h / 2)[:, None]
    p2 = p1 + v * h[:, None]
    p3 = c + u * (w / 2)[:, None] + v * (h / 2)[:, None]
    p4 = p1 + u * w[:, None]
    return np.stack([p1, p2, p3, p4], axis=1)


def _fill(shape: tuple[int, int], corners: np.ndarray) -> np.ndarray:
    out = np.zeros(shape, np.uint8)
    pts = np.round(corners * 16).astype(np.int32)  # 4 fractional bits: sub-pixel accurate fill
    cv2.fillPoly(out, [pts], 1, lineType=cv2.LINE_8, shift=4)
    return out.astype(bool)


def render_grasp_maps(rects: np.ndarray, height: int, width: int, width_scale: float = WIDTH_SCALE,
                      sigma: float = MAP_SIGMA, opening_px: np.ndarray | None = None) -> np.ndarray:
    """(4, H, W) float32 training maps (quality, sin 2θ, cos 2θ, width) for (M, 5) rectangles.

    `opening_px`: the opening each width-map value encodes (default: the rectangles' own widths);
    given when drawing in a resized frame, whose widths map values must stay in original pixels.
    Later rectangles overwrite earlier ones where they overlap, as in the release.
    """
    rects = np.asarray(rects, dtype=np.float64).reshape(-1, 5)
    openings = rects[:, 3] if opening_px is None else np.asarray(opening_px, dtype=np.float64).reshape(-1)
    fill = np.zeros((height, width), np.float32)
    sin = np.zeros((height, width), np.float32)
    cos = np.ones((height, width), np.float32)
    wid = np.zeros((height, width), np.float32)
    for r, opening in zip(rects, openings):
        half = r.copy()
        half[3] = r[3] / 2  # filled at half the opening: the centre region is where to grasp
        m = _fill((height, width), rectangle_corners(half)[0])
        t = math.radians(r[2])
        fill[m] = 1.0
        sin[m] = math.sin(2 * t)
        cos[m] = math.cos(2 * t)
        wid[m] = min(max(opening, 0.0), width_scale) / width_scale
    blur = dict(ksize=(0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REPLICATE)
    quality = cv2.GaussianBlur(fill, **blur)
    wid = cv2.GaussianBlur(wid, **blur)
    return np.stack([quality, sin, cos, wid]).astype(np.float32)


def find_peaks(quality: np.ndarray, top_n: int, min_distance: int = 2, threshold: float = 0.4) -> np.ndarray:
    """(K, 2) (row, col) local maxima of `quality`, best first, K <= top_n (see the module doc)."""
    q = np.asarray(quality)
    if q.dtype not in (np.float32, np.float64):
        q = q.astype(np.float32)  # exact for every narrower float, so the peaks do not move
    size = 2 * min_distance + 1
    # A grey dilation is the (size x size) maximum filter; its default border (the dtype's lowest
    # value) gives what scipy's "nearest" mode does, since a replicated edge pixel is already in
    # the window. 25-30x faster than ndimage.maximum_filter on a 640 x 480 map (0.3 vs 7-8 ms).
    neighbourhood_max = cv2.dilate(q, np.ones((size, size), np.uint8))
    peaks = (q == neighbourhood_max) & (q > threshold)
    if min_distance > 0:
        peaks[:min_distance], peaks[-min_distance:] = False, False
        peaks[:, :min_distance], peaks[:, -min_distance:] = False, False
    rows, cols = np.nonzero(peaks)
    order = np.argsort(-q[rows, cols], kind="stable")
    chosen: list[tuple[int, int]] = []
    for i in order:  # greedy spacing: drop peaks within min_distance of a better one (plateaus)
        r, c = int(rows[i]), int(cols[i])
        if all(max(abs(r - a), abs(c - b)) > min_distance for a, b in chosen):
            chosen.append((r, c))
            if len(chosen) == top_n:
                break
    return np.array(chosen, dtype=np.int64).reshape(-1, 2)


def decode_grasps(quality: np.ndarray, sin: np.ndarray, cos: np.ndarray, width: np.ndarray, top_n: int = 5,
                  min_distance: int = 2, threshold: float = 0.4, grasp_height: float = GRASP_HEIGHT,
                  width_scale: float = WIDTH_SCALE) -> list[GraspRectangle]:
    """The top-N grasps of predicted (H, W) maps, best first."""
    out = []
    for r, c in find_peaks(quality, top_n, min_distance, threshold):
        theta = math.degrees(math.atan2(float(sin[r, c]), float(cos[r, c])) / 2)
        out.append(GraspRectangle(float(c), float(r), float(fold_angle(theta)), float(width[r, c]) * width_scale,
                                  float(grasp_height), float(quality[r, c])))
    return out


def decode_grasps_letterboxed(maps: np.ndarray, inverse: np.ndarray, size: tuple[int, int], top_n: int = 5,
                              quality_factor: np.ndarray | None = None, min_distance: int = 2,
                              threshold: float = 0.4, grasp_height: float = GRASP_HEIGHT,
                              width_scale: float = WIDTH_SCALE) -> list[GraspRectangle]:
    """`decode_grasps` of (4, S, S) letterboxed maps warped back to the (h, w) image, warping in
    full only the quality map (where the peaks are found) and reading sin / cos / width at the
    chosen peaks: 3 of the 4 full-frame cubic warps are skipped (results equal to ~2e-5 in the maps'
    values; tested). `quality_factor` (h, w) multiplies the warped quality (a mask, say)."""
    h, w = size
    quality = cv2.warpAffine(np.ascontiguousarray(maps[0], dtype=np.float32), np.asarray(inverse, dtype=np.float64),
                             (int(w), int(h)), flags=cv2.INTER_CUBIC, borderValue=0.0)
    if quality_factor is not None:
        quality = quality * quality_factor
    peaks = find_peaks(quality, top_n, min_distance, threshold)
    values = unletterbox_at(maps[1:4], inverse, peaks)
    out = []
    for (r, c), (sin, cos, width) in zip(peaks, values):
        theta = math.degrees(math.atan2(float(sin), float(cos)) / 2)
        out.append(GraspRectangle(float(c), float(r), float(fold_angle(theta)), float(width) * width_scale,
                                  float(grasp_height), float(quality[r, c])))
    return out


def rectangle_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Exact IoU of two rectangles (x, y, angle, width, height), by convex polygon intersection."""
    pa = rectangle_corners(a)[0].astype(np.float32)
    pb = rectangle_corners(b)[0].astype(np.float32)
    area_a, area_b = float(a[3] * a[4]), float(b[3] * b[4])
    if area_a <= 0 or area_b <= 0:
        return 0.0
    inter, _ = cv2.intersectConvexConvex(pa, pb)
    inter = max(float(inter), 0.0)
    return inter / (area_a + area_b - inter)


# -- the release's evaluation geometry, reproduced for its numbers ("release" rules) -------------

def _release_box(x, y, w, h, theta) -> np.ndarray:
    # the release: np.int0(cv2.boxPoints(((x, y), (w, h), -θ))), truncation toward zero
    return np.trunc(cv2.boxPoints(((float(x), float(y)), (float(w), float(h)), -float(theta)))).astype(np.int64)


def _release_raster(box: np.ndarray, shape=(480, 640)) -> np.ndarray:
    """The pixel set skimage.draw.polygon(box[:, 0], box[:, 1], shape) gives (scikit-image 0.26,
    boundary pixels included), on the grid the release then builds: it passes x as rows, so only
    x < 480 and y < 480 survive."""
    r, c = box[:, 0].astype(np.float64), box[:, 1].astype(np.float64)
    minr, maxr = int(max(0, r.min())), min(shape[0] - 1, int(math.ceil(r.max())))
    minc, maxc = int(max(0, c.min())), min(shape[1] - 1, int(math.ceil(c.max())))
    if maxr < minr or maxc < minc:
        return np.zeros((0, 2), np.int64)
    rr, cc = np.meshgrid(np.arange(minr, maxr + 1, dtype=np.float64), np.arange(minc, maxc + 1, dtype=np.float64), indexing="ij")
    inside = np.zeros(rr.shape, bool)
    boundary = np.zeros(rr.shape, bool)  # skimage counts vertices and edge points as inside
    j = len(r) - 1
    for i in range(len(r)):  # crossing-number test with skimage's half-open edge rule
        yi, yj, xi, xj = r[i], r[j], c[i], c[j]
        boundary |= (cc == xi) & (rr == yi)
        if yi != yj:
            crosses = ((yi <= rr) & (rr < yj)) | ((yj <= rr) & (rr < yi))
            xcross = (xj - xi) * (rr - yi) / (yj - yi) + xi
            boundary |= crosses & (cc == xcross)
            inside ^= crosses & (cc < xcross)
        else:
            boundary |= (rr == yi) & ((cc - xi) * (cc - xj) <= 0)
        j = i
    inside |= boundary
    pts = np.stack([rr[inside], cc[inside]], axis=1).astype(np.int64)
    keep = (pts[:, 0] < shape[1]) & (pts[:, 1] < shape[0])  # the release's masks, as written
    return pts[keep]


def release_rectangle_iou(pred: np.ndarray, gt: np.ndarray, angle_threshold: float = 30.0) -> float:
    """The release's calculate_iou: its angle gate, rasterised rectangles on its swapped grid."""
    if abs(pred[2] - gt[2]) > angle_threshold and abs(pred[2] + gt[2]) > angle_threshold:
        return 0.0
    a = _release_raster(_release_box(gt[0], gt[1], gt[3], gt[4], gt[2]))
    b = _release_raster(_release_box(pred[0], pred[1], pred[3], pred[4], pred[2]))
    sa = {tuple(p) for p in a.tolist()}
    sb = {tuple(p) for p in b.tolist()}
    union = len(sa | sb)
    return len(sa & sb) / union if union else 0.0


def jacquard_hit(preds: Sequence[np.ndarray] | np.ndarray, gts: np.ndarray, rules: str = "correct",
                 angle_threshold: float = 30.0, iou_threshold: float = 0.25) -> bool:
    """Is any prediction right? Right: within `angle_threshold` of some ground-truth rectangle
    (modulo 180°) with IoU above `iou_threshold`. `rules="release"` applies the release's
    geometry instead (ground-truth height 20, width clipped to 100, its angle gate, rasterised IoU)."""
    preds = np.asarray(preds, dtype=np.float64).reshape(-1, 5)
    gts = np.asarray(gts, dtype=np.float64).reshape(-1, 5)
    if len(preds) == 0 or len(gts) == 0:
        return False
    if rules == "release":
        gts = gts.copy()
        gts[:, 4] = GRASP_HEIGHT
        gts[:, 3] = np.clip(gts[:, 3], 0, WIDTH_SCALE)
        best = max(release_rectangle_iou(p, g, angle_threshold) for g in gts for p in preds)
        return best > iou_threshold
    if rules != "correct":
        raise ValueError(f"jacquard rules must be 'correct' or 'release', got {rules!r}")
    for p in preds:
        for g in gts:
            if angle_difference(p[2], g[2]) < angle_threshold and rectangle_iou(p, g) > iou_threshold:
                return True
    return False
