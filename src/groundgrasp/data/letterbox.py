"""Letterboxing as the release does it: scale to fit, centre, pad with the CLIP mean colour."""

from __future__ import annotations

import cv2
import numpy as np
import torch

CLIP_MEAN = np.array([0.48145466, 0.4578275, 0.40821073], dtype=np.float32)
CLIP_STD = np.array([0.26862954, 0.26130258, 0.27577711], dtype=np.float32)


def letterbox_matrix(h: int, w: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Forward and inverse 2x3 affine matrices mapping an (h, w) image into a size x size square."""
    scale = min(size / h, size / w)
    nh, nw = h * scale, w * scale
    tx, ty = (size - nw) / 2, (size - nh) / 2
    fwd = np.array([[scale, 0, tx], [0, scale, ty]], dtype=np.float64)
    inv = np.array([[1 / scale, 0, -tx / scale], [0, 1 / scale, -ty / scale]], dtype=np.float64)
    return fwd, inv


def letterbox_image(img: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """RGB uint8 (h, w, 3) -> float32 normalised (3, size, size) and the inverse matrix."""
    fwd, inv = letterbox_matrix(img.shape[0], img.shape[1], size)
    pad = tuple(float(c) for c in CLIP_MEAN * 255)
    out = cv2.warpAffine(img, fwd, (size, size), flags=cv2.INTER_CUBIC, borderValue=pad)
    out = (out.astype(np.float32) / 255.0 - CLIP_MEAN) / CLIP_STD
    return out.transpose(2, 0, 1), inv


def letterbox_mask(mask: np.ndarray, size: int) -> np.ndarray:
    fwd, _ = letterbox_matrix(mask.shape[0], mask.shape[1], size)
    return cv2.warpAffine(mask.astype(np.uint8), fwd, (size, size), flags=cv2.INTER_NEAREST, borderValue=0)


def unletterbox_probs(probs: torch.Tensor, inverse: torch.Tensor, sizes) -> list[torch.Tensor]:
    """Warp (B, S, S) probabilities back to each image's original (h, w), cubic as the release."""
    out = []
    for p, m, (h, w) in zip(probs.detach().float().cpu().numpy(), inverse.cpu().numpy(), sizes):
        back = cv2.warpAffine(p, m.astype(np.float64), (int(w), int(h)), flags=cv2.INTER_CUBIC, borderValue=0.0)
        out.append(torch.from_numpy(back))
    return out


def unletterbox_maps(maps: torch.Tensor, inverse: torch.Tensor, sizes) -> list[np.ndarray]:
    """Warp (B, C, S, S) maps back to each image's original (h, w), cubic as the release: (C, h, w) each."""
    out = []
    for m, inv, (h, w) in zip(maps.detach().float().cpu().numpy(), inverse.cpu().numpy(), sizes):
        parts = []
        for c in range(0, m.shape[0], 4):  # OpenCV's cubic warp takes at most 4 channels at a time
            back = cv2.warpAffine(np.ascontiguousarray(m[c:c + 4].transpose(1, 2, 0)), inv.astype(np.float64),
                                  (int(w), int(h)), flags=cv2.INTER_CUBIC, borderValue=0.0)
            parts.append(back.reshape(int(h), int(w), -1).transpose(2, 0, 1))
        out.append(np.concatenate(parts, axis=0))
    return out


def unletterbox_at(maps: np.ndarray, inverse: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(C, S, S) maps warped back as `unletterbox_maps` does, but only at (K, 2) (row, col) pixels
    of the original image: (K, C). One 1 x 1 cubic warp per point, so the cost does not grow with
    the image; values equal the full warp's to ~2e-5 (OpenCV's fixed-point grid, measured)."""
    points = np.asarray(points, dtype=np.int64).reshape(-1, 2)
    hwc = np.ascontiguousarray(np.asarray(maps, dtype=np.float32).transpose(1, 2, 0))
    # warpAffine inverts the matrix it is given; with WARP_INVERSE_MAP it takes (dst -> src) as is
    dst_to_src = cv2.invertAffineTransform(np.asarray(inverse, dtype=np.float64))
    out = np.zeros((len(points), hwc.shape[2]), np.float32)
    for i, (r, c) in enumerate(points):
        m = dst_to_src.copy()
        m[:, 2] += m[:, 0] * c + m[:, 1] * r  # the 1 x 1 output's origin is pixel (r, c)
        for k in range(0, hwc.shape[2], 4):  # OpenCV's cubic warp takes at most 4 channels
            out[i, k:k + 4] = cv2.warpAffine(np.ascontiguousarray(hwc[..., k:k + 4]), m, (1, 1),
                                             flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
                                             borderValue=0.0).reshape(-1)
    return out
