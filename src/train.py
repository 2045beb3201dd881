"""Train a groundgrasp model: python src/train.py task=res backbone=r50 data=refcoco"""

import hydra
from omegaconf import DictConfig

from groundgrasp.training.run import train


@hydra.main(version_base="1.3", config_path="../conf", config_name="train")
def main(cfg: DictConfig) -> float | None:
    metrics, _ = train(cfg)
    return metrics.get(cfg.task.monitor)  # what a sweep optimiser reads


if __name__ == "__main__":
    main()
