"""Serve models over HTTP (see groundgrasp.serving):

    python src/serve.py ckpt=artifacts/etrg_r50 port=8000
    curl -F image=@scene.png -F depth=@depth.png -F text="the red mug" http://127.0.0.1:8000/predict
"""

from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

HOW_TO_GET_A_MODEL = (
    "serve needs ckpt=<artifact folder, hub id or .ckpt> (or a list). To make one here: "
    "`python src/train.py experiment=quickstart` (about 10 minutes on 2 cores), then "
    "`python -m groundgrasp.hub export logs/res/runs/<run>/checkpoints/last.ckpt artifacts/quickstart` "
    "and `python src/serve.py ckpt=artifacts/quickstart` (a .ckpt can also be served directly)"
)


@hydra.main(version_base="1.3", config_path="../conf", config_name="serve")
def main(cfg: DictConfig) -> None:
    from groundgrasp.hub.loading import load_model
    from groundgrasp.inference import Predictor
    from groundgrasp.serving import Limits, serve

    if cfg.ckpt is None:
        raise SystemExit(HOW_TO_GET_A_MODEL)
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    ckpts = [str(c) for c in OmegaConf.to_container(cfg.ckpt)] if OmegaConf.is_list(cfg.ckpt) else [str(cfg.ckpt)]
    names = [str(n) for n in OmegaConf.to_container(cfg.names)] if cfg.names is not None else [Path(c.rstrip("/")).stem for c in ckpts]
    if len(names) != len(ckpts) or len(set(names)) != len(names):
        raise SystemExit(f"names={names} must give one distinct name per ckpt ({len(ckpts)} given)")
    predictors = {}
    for name, ckpt in zip(names, ckpts):
        model = load_model(ckpt, weights=cfg.weights, device=cfg.device)
        predictors[name] = Predictor(model, threshold=cfg.threshold, top_k=cfg.top_k, precision=cfg.precision,
                                     channels_last=cfg.channels_last, grasps_on_predicted_mask=cfg.grasps_on_predicted_mask)
    serve(predictors, host=cfg.host, port=int(cfg.port), limits=Limits(**OmegaConf.to_container(cfg.limits)),
          sources=dict(zip(names, ckpts)), graceful_s=float(cfg.graceful_s))


if __name__ == "__main__":
    main()
