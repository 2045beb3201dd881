"""The Gradio demo (see groundgrasp.demo):

    python src/demo.py ckpt=artifacts/quickstart_rgs            # then open http://127.0.0.1:7860
"""

from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf


@hydra.main(version_base="1.3", config_path="../conf", config_name="demo")
def main(cfg: DictConfig) -> None:
    from groundgrasp.demo import HOW_TO_GET_A_MODEL, DemoModels, build_demo, example_scenes

    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    models = None
    if cfg.ckpt is None:
        print(HOW_TO_GET_A_MODEL)
    else:
        ckpts = [str(c) for c in OmegaConf.to_container(cfg.ckpt)] if OmegaConf.is_list(cfg.ckpt) else [str(cfg.ckpt)]
        names = [str(n) for n in OmegaConf.to_container(cfg.names)] if cfg.names is not None else [Path(c.rstrip("/")).stem for c in ckpts]
        if len(names) != len(ckpts) or len(set(names)) != len(names):
            raise SystemExit(f"names={names} must give one distinct name per ckpt ({len(ckpts)} given)")
        models = DemoModels(ckpts, names, weights=cfg.weights, device=cfg.device, threshold=cfg.threshold, top_k=cfg.top_k,
                            grasps_on_predicted_mask=cfg.grasps_on_predicted_mask)
    examples = example_scenes(Path(cfg.examples_dir)) if cfg.examples and models is not None else []
    build_demo(models, examples).launch(
        server_name=cfg.host, server_port=int(cfg.port), share=bool(cfg.share))


if __name__ == "__main__":
    main()
