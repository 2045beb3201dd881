# @package _global_
# Main training config: python src/train.py task=res backbone=r50 data=refcoco
defaults:
  - _self_
  - paths: default
  - backbone: r50
  - data: synthetic_res   # before task: a task may choose its own default dataset
  - task: res
  - trainer: cpu
  - logger: csv
  - callbacks: default
  - hydra: default
  - experiment: null
  - variant: null        # Table II rows: paper, decoder_only, no_fl, bridger, pwam, full (conf/variant)
  - debug: null

seed: 0
# torch intra-op threads (null: all cores). Threads plus data-loader workers should not exceed
# the cores: oversubscription slows a 2-core machine down by an order of magnitude.
threads: null
ckpt_path: null   # resume: a checkpoint path, or "last" for this run folder's last.ckpt
test_after_training: true
print_summary: true
channels_last: false   # convert the model and inputs to channels-last (faster convolutions)
# Cheaper training kernels (README "Speed and memory"): dropout masks from 16-bit random slices, attention
# dropout without PyTorch's slow CPU path, the projector's convolution as a matrix product, the frozen CLIP
# stored in bf16 under bf16 training. Same model and distributions, not bit-identical to false (the
# README's quickstart figures were measured with false).
fast_training: false
# Keep the frozen CLIP's sentence-independent image features (the image path up to the first fusion) per
# image, up to this many MiB, and reuse them when an image comes again (its other sentences, later epochs,
# each validation): the same numbers, less work (training/frame_cache.py). 0: off. Switched off, with a
# warning, where the image path trains (backbone.finetune / batchnorm=train) or frames are new (task=rga).
frame_cache_mb: 0
