"""Pretrain a small CLIP on rendered scenes: python src/pretrain.py [pretrain=smoke] [out=...]"""

import sys

import hydra
from omegaconf import DictConfig, OmegaConf

from groundgrasp.pretraining import PretrainConfig, pretrain


@hydra.main(version_base="1.3", config_path="../conf", config_name="pretrain")
def main(cfg: DictConfig) -> None:
    recipe = {"command": "python src/pretrain.py " + " ".join(sys.argv[1:]), "overrides": sys.argv[1:]}
    pretrain(PretrainConfig.from_dict(OmegaConf.to_container(cfg.pretrain, resolve=True)), cfg.out,
             recipe=recipe, progress=cfg.progress)


if __name__ == "__main__":
    main()
