# @package _global_
# Evaluation: python src/eval.py task=res data=refcoco ckpt_path=path/to/best.ckpt
defaults:
  - _self_
  - paths: default
  - backbone: r50
  - data: synthetic_res   # before task: a task may choose its own default dataset
  - task: res
  - trainer: cpu
  - logger: none
  - hydra: default
  - experiment: null
  - debug: null

seed: 0
threads: null
channels_last: false
ckpt_path: ???
splits: null   # null: every test split of the dataset
