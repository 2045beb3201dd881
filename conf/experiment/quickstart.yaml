# @package _global_
# ETOG on the bundled synthetic tabletop data, on a 2-core CPU in about 10 minutes:
#   python src/train.py experiment=quickstart
# A small random-weight CLIP (backbone=tiny), 224 px, a 128-wide decoder, a wall-clock budget.
defaults:
  - override /backbone: tiny
  - override /task: res
  - override /data: synthetic_res

threads: 2
backbone:
  image_size: 224
task:
  model:
    dim: 128
    decoder_ffn_dim: 128
  optimizer:
    lr: 1.0e-3
  scheduler:
    name: cosine
    warmup_steps: 50
data:
  batch_size: 16
  eval_batch_size: 32
  synthetic:
    scenes: 500
trainer:
  max_epochs: 8
  max_time: "00:00:07:30"
  precision: bf16-mixed
