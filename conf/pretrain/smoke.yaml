# A few steps of the same pipeline (tests): few scenes, one process.
defaults:
  - mini
  - _self_
scenes: 12
heldout_scenes: 6
steps: 3
batch_size: 4
warmup_steps: 1
workers: 1
log_every: 1
