# @package _global_
# The paper's Table III row ETRG-A RN50 (w/o depth) on OCID-VLG, with the release's recipe: AdamW 1e-4
# (wd 0.01), polynomial decay (0.9) per step, 40 epochs, batch 10, 416 px, context 20.
# Needs the OpenAI RN50 weights and OCID-VLG (data/README.md).
defaults:
  - override /backbone: r50
  - override /task: rgs
  - override /data: ocid_vlg
  - override /trainer: gpu

task:
  model: {depth: false}
  optimizer: {name: adamw, lr: 1.0e-4, weight_decay: 0.01}
  scheduler: {name: poly, power: 0.9}
data:
  version: multiple
  batch_size: 10
trainer:
  max_epochs: 40
