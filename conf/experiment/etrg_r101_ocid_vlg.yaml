# @package _global_
# The paper's Table III row ETRG-A RN101 (with depth) on OCID-VLG, with the release's recipe: AdamW 1e-4
# (wd 0.01), polynomial decay (0.9) per step, 40 epochs, batch 11, 416 px, context 20.
# Needs the OpenAI RN101 weights and OCID-VLG (data/README.md).
defaults:
  - override /backbone: r101
  - override /task: rgs
  - override /data: ocid_vlg
  - override /trainer: gpu

task:
  model: {depth: true}
  optimizer: {name: adamw, lr: 1.0e-4, weight_decay: 0.01}
  scheduler: {name: poly, power: 0.9}
data:
  version: multiple
  batch_size: 11
trainer:
  max_epochs: 40
