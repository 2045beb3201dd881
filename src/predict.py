"""Predict masks and grasps for one image:

    python src/predict.py ckpt=artifacts/etrg_r50 image=scene.png depth=depth.png text="the red mug"

writes <out>/<image stem>.png (overlay: mask, grasps or affordance, the sentence) and
<out>/<image stem>.json (mask area and box, grasps as centre / angle / width in image pixels, scores).
"""

import json
from pathlib import Path

import cv2
import hydra
import torch
from omegaconf import DictConfig, OmegaConf


@hydra.main(version_base="1.3", config_path="../conf", config_name="predict")
def main(cfg: DictConfig) -> None:
    from groundgrasp.hub.loading import load_model
    from groundgrasp.inference import Predictor, load_depth, load_image, overlay_picture

    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    text = OmegaConf.to_container(cfg.text) if OmegaConf.is_list(cfg.text) else str(cfg.text)
    rgb = load_image(cfg.image)  # fail on a bad image or depth before the model is built
    if cfg.depth is not None:
        load_depth(cfg.depth, rgb.shape[:2])
    if cfg.backend == "openvino" and str(cfg.ckpt).endswith(".onnx"):
        from groundgrasp.onnx_export import load_openvino

        model = load_openvino(cfg.ckpt, threads=cfg.threads, precision=cfg.precision)
    else:
        model = load_model(cfg.ckpt, weights=cfg.weights, device=cfg.device)  # a .onnx file loads on ONNX Runtime
    predictor = Predictor(model, threshold=cfg.threshold, top_k=cfg.top_k, precision=cfg.precision,
                          channels_last=cfg.channels_last, backend=cfg.backend,
                          grasps_on_predicted_mask=cfg.grasps_on_predicted_mask)
    preds = predictor(rgb, text, cfg.depth)
    preds = preds if isinstance(preds, list) else [preds]
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = Path(cfg.image).stem
    cv2.imwrite(str(out / f"{stem}.png"), cv2.cvtColor(overlay_picture(rgb, preds), cv2.COLOR_RGB2BGR))
    record = {"image": str(cfg.image), "depth": cfg.depth, "ckpt": str(cfg.ckpt), "task": model.task,
              "image_size": list(rgb.shape[:2]), "predictions": [p.to_dict() for p in preds]}
    (out / f"{stem}.json").write_text(json.dumps(record, indent=2))
    for p in preds:
        extra = f", {len(p.grasps)} grasps" if p.task == "rgs" else ""
        print(f"{p.text!r}: mask {p.area} px, box {p.box}, score {p.score:.3f}{extra}")
    print(f"wrote {out / (stem + '.png')} and {out / (stem + '.json')}")


if __name__ == "__main__":
    main()
