# @package _global_
# The paper's ETOG vitb16 row on refcocog with the release's recipe (AdamW 1.0e-4, x0.1 at epoch 30, 50 epochs, batch 16).
defaults:
  - override /backbone: vitb16
  - override /task: res
  - override /data: refcocog
  - override /trainer: gpu

task:
  optimizer: {name: adamw, lr: 1.0e-4, weight_decay: 0.01}
  scheduler: {name: multistep, milestones: [30], gamma: 0.1}
data:
  batch_size: 16
trainer:
  max_epochs: 50
