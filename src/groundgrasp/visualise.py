"""Pictures of predictions: ground truth vs predicted mask with the sentence, and f_c's attention;
for grasp synthesis, the ground-truth and the top-5 predicted grasp rectangles and the quality map.

The attention map is the paper's Fig. 3: f_c summed over channels, squashed by a sigmoid and
upsampled to the image, as the release draws it.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import lightning as L
import numpy as np
import torch
import torch.nn.functional as F

from .data.letterbox import CLIP_MEAN, CLIP_STD


def denormalise(image: torch.Tensor) -> np.ndarray:
    """(3, H, W) CLIP-normalised -> (H, W, 3) uint8 RGB."""
    img = image.detach().float().cpu().numpy().transpose(1, 2, 0) * CLIP_STD + CLIP_MEAN
    return (img.clip(0, 1) * 255).astype(np.uint8)


def overlay(rgb: np.ndarray, mask: np.ndarray, colour=(0, 255, 0), alpha: float = 0.5) -> np.ndarray:
    out = rgb.copy()
    m = mask.astype(bool)
    out[m] = (out[m] * (1 - alpha) + np.array(colour) * alpha).astype(np.uint8)
    contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(out, contours, -1, tuple(int(c) for c in colour), 1)
    return out


def attention_map(fc: torch.Tensor, size: tuple[int, int]) -> np.ndarray:
    """f_c (C, h, w) -> (H, W) uint8 heat map in [0, 255]."""
    a = torch.sigmoid(F.interpolate(fc.detach().float().sum(0)[None, None], size=size, mode="bilinear", align_corners=True))[0, 0]
    a = (a - a.min()) / (a.max() - a.min() + 1e-8)
    return (a.cpu().numpy() * 255).astype(np.uint8)


def segmentation_panel(image, gt_mask, prob, fc, sentence: str, threshold: float = 0.35) -> np.ndarray:
    """One RGB picture: [ground truth | prediction | f_c attention], the sentence above."""
    rgb = denormalise(image)
    h, w = rgb.shape[:2]
    gt = overlay(rgb, gt_mask.detach().cpu().numpy() > 0.5, (0, 200, 0))
    pred = overlay(rgb, prob.detach().float().cpu().numpy() > threshold, (230, 40, 40))
    heat = cv2.cvtColor(cv2.applyColorMap(attention_map(fc, (h, w)), cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB)
    heat = cv2.addWeighted(rgb, 0.4, heat, 0.6, 0)
    body = np.concatenate([gt, pred, heat], axis=1)
    header = np.full((28, body.shape[1], 3), 255, np.uint8)
    cv2.putText(header, sentence[:80], (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    for i, label in enumerate(("ground truth", "prediction", "f_c attention")):
        cv2.putText(body, label, (i * w + 4, h - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([header, body], axis=0)


def draw_grasps(rgb: np.ndarray, rects, colour=(255, 0, 0), jaw_colour=(0, 0, 255)) -> np.ndarray:
    """Grasp rectangles drawn as in OCID-VLG's pictures: the jaws (height sides) in `jaw_colour`."""
    from .grasp import rectangle_corners

    out = rgb.copy()
    rects = np.asarray(rects, dtype=np.float64).reshape(-1, 5)
    for corners in rectangle_corners(rects):
        p = [tuple(int(round(v)) for v in c) for c in corners]
        cv2.line(out, p[0], p[3], colour, 1, cv2.LINE_AA)  # p1-p4 and p2-p3 span the opening
        cv2.line(out, p[1], p[2], colour, 1, cv2.LINE_AA)
        cv2.line(out, p[0], p[1], jaw_colour, 2, cv2.LINE_AA)  # the jaws
        cv2.line(out, p[2], p[3], jaw_colour, 2, cv2.LINE_AA)
    return out


def to_letterbox_frame(rects, inverse: np.ndarray) -> np.ndarray:
    """(M, 5) rectangles in original pixels -> the letterboxed frame the model sees."""
    rects = np.asarray(rects, dtype=np.float64).reshape(-1, 5).copy()
    inv = np.asarray(inverse, dtype=np.float64)
    scale = 1.0 / inv[0, 0]
    rects[:, 0] = (rects[:, 0] - inv[0, 2]) * scale
    rects[:, 1] = (rects[:, 1] - inv[1, 2]) * scale
    rects[:, 3:5] *= scale
    return rects


def grasp_panel(image, gt_mask, gt_rects, prob, pred_rects, quality, sentence: str, threshold: float = 0.35) -> np.ndarray:
    """[ground truth mask + rectangles | predicted mask + top-5 grasps | quality map], sentence above.
    Rectangles are (M, 5) in the picture's (letterboxed) pixels."""
    rgb = denormalise(image)
    h, w = rgb.shape[:2]
    gt = draw_grasps(overlay(rgb, gt_mask.detach().cpu().numpy() > 0.5, (0, 200, 0)), gt_rects)
    pred = overlay(rgb, prob.detach().float().cpu().numpy() > threshold, (230, 40, 40))
    pred = draw_grasps(pred, pred_rects, colour=(255, 255, 0), jaw_colour=(255, 0, 255))
    q = (quality.detach().float().cpu().numpy().clip(0, 1) * 255).astype(np.uint8)
    heat = cv2.addWeighted(rgb, 0.35, cv2.cvtColor(cv2.applyColorMap(q, cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB), 0.65, 0)
    body = np.concatenate([gt, pred, heat], axis=1)
    header = np.full((28, body.shape[1], 3), 255, np.uint8)
    cv2.putText(header, sentence[:80], (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    for i, label in enumerate(("ground truth", "prediction (top 5)", "grasp quality")):
        cv2.putText(body, label, (i * w + 4, h - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([header, body], axis=0)


class ValidationPictures(L.Callback):
    """Saves a few validation pictures per epoch under <run>/pictures and hands them to the logger."""

    def __init__(self, samples: int = 4, dirname: str = "pictures"):
        self.samples = samples
        self.dirname = dirname

    def on_validation_batch_end(self, trainer, pl_module, outputs, batch, batch_idx, dataloader_idx=0):
        if self.samples <= 0 or batch_idx != 0 or trainer.sanity_checking or not trainer.is_global_zero:
            return
        out_dir = Path(trainer.default_root_dir) / self.dirname
        out_dir.mkdir(parents=True, exist_ok=True)
        threshold = pl_module.val_metrics["mask"].threshold
        probs = torch.sigmoid(outputs.logits.float())[:, 0]
        grasp = getattr(outputs, "grasp", None)
        pictures, captions = [], []
        for i in range(min(self.samples, probs.shape[0])):
            if grasp is not None:
                inv = batch["inverse_affine"][i].numpy()
                # decoded on the letterboxed maps: centres are in its pixels already, but the width
                # map (and the fixed height) are in original pixels
                preds = np.array([g.as_array() for g in pl_module.decode(grasp[i].float().cpu().numpy(), 5)]).reshape(-1, 5)
                preds[:, 3:5] /= inv[0, 0]
                pic = grasp_panel(batch["image"][i], batch["mask"][i, 0], to_letterbox_frame(batch["grasps"][i].numpy(), inv),
                                  probs[i], preds, grasp[i, 0], batch["sentence"][i], threshold)
            else:
                pic = segmentation_panel(batch["image"][i], batch["mask"][i, 0], probs[i], outputs.fc[i], batch["sentence"][i], threshold)
            path = out_dir / f"epoch{trainer.current_epoch:03d}_sample{i}.png"
            cv2.imwrite(str(path), cv2.cvtColor(pic, cv2.COLOR_RGB2BGR))
            pictures.append(pic)
            captions.append(batch["sentence"][i])
        log_pictures(trainer, "val/pictures", pictures, captions)


def log_pictures(trainer, key: str, pictures: list[np.ndarray], captions: list[str]) -> None:
    """Send pictures to whichever loggers can take them (CSV keeps the PNG files only)."""
    from lightning.pytorch.loggers import TensorBoardLogger, WandbLogger

    for logger in trainer.loggers:
        if isinstance(logger, WandbLogger):
            logger.log_image(key=key, images=pictures, caption=captions, step=trainer.global_step)
        elif isinstance(logger, TensorBoardLogger):
            for i, pic in enumerate(pictures):
                logger.experiment.add_image(f"{key}/{i}", pic, trainer.global_step, dataformats="HWC")


def affordance_panel(rgb: np.ndarray, probs: np.ndarray, choice: tuple[int, int, int], instruction: str, outcome: str,
                     target_mask: np.ndarray | None = None) -> np.ndarray:
    """ETRG-B: [observation + chosen grasp (+ target outline) | the R affordance maps, each labelled
    with its closing-axis angle], the instruction and the outcome above."""
    row, col, rot = choice
    n_rot, size = probs.shape[0], rgb.shape[0]
    obs = rgb.copy()
    if target_mask is not None and target_mask.any():
        contours, _ = cv2.findContours(target_mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(obs, contours, -1, (0, 255, 0), 1)
    angle = 180.0 * rot / n_rot
    obs = draw_grasps(obs, np.array([[col, row, angle, 30.0, 10.0]]), colour=(255, 255, 0), jaw_colour=(255, 0, 255))
    maps = []
    for r in range(n_rot):
        m = probs[r]
        if m.shape[0] != size:
            m = cv2.resize(m, (size, size), interpolation=cv2.INTER_LINEAR)
        heat = cv2.cvtColor(cv2.applyColorMap((m.clip(0, 1) * 255).astype(np.uint8), cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB)
        heat = cv2.addWeighted(rgb, 0.3, heat, 0.7, 0)
        cv2.putText(heat, f"{180 * r / n_rot:.0f} deg max {m.max():.2f}", (4, size - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (255, 255, 255), 1, cv2.LINE_AA)
        if r == rot:
            cv2.rectangle(heat, (0, 0), (size - 1, size - 1), (255, 255, 0), 2)
        maps.append(heat)
    while len(maps) % 3:
        maps.append(np.zeros_like(rgb))
    grid = np.concatenate([np.concatenate(maps[i:i + 3], axis=1) for i in range(0, len(maps), 3)], axis=0)
    left = np.zeros((grid.shape[0], size, 3), np.uint8)
    left[:size] = obs
    body = np.concatenate([left, grid], axis=1)
    header = np.full((44, body.shape[1], 3), 255, np.uint8)
    cv2.putText(header, instruction[:90], (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(header, f"grasp at ({col}, {row}), {angle:.0f} deg: {outcome}"[:100], (6, 38), cv2.FONT_HERSHEY_SIMPLEX,
                0.45, (90, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([header, body], axis=0)
