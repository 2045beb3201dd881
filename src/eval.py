"""Evaluate a checkpoint on every split: python src/eval.py task=res data=refcoco ckpt_path=..."""

import hydra
from omegaconf import DictConfig

from groundgrasp.training.run import evaluate


@hydra.main(version_base="1.3", config_path="../conf", config_name="eval")
def main(cfg: DictConfig) -> None:
    evaluate(cfg)


if __name__ == "__main__":
    main()
