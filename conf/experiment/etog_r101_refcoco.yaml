# @package _global_
# The paper's ETOG r101 row on refcoco with the release's recipe (AdamW 5.0e-5, x0.1 at epoch 30, 50 epochs, batch 16).
defaults:
  - override /backbone: r101
  - override /task: res
  - override /data: refcoco
  - override /trainer: gpu

task:
  optimizer: {name: adamw, lr: 5.0e-5, weight_decay: 0.01}
  scheduler: {name: multistep, milestones: [30], gamma: 0.1}
data:
  batch_size: 16
trainer:
  max_epochs: 50
