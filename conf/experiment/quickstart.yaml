# @package _global_
# ETOG on the bundled synthetic tabletop data, on a 2-core CPU in under 10 minutes (530-564 s on the
# EPYC of 2026-12-18; 2.6-4x that on the slowest 2-core EPYC seen: the run prints its pace 25 steps in):
#   python src/train.py experiment=quickstart
# On the mini CLIP pretrained here (backbone=mini, frozen; backbone.weights=null gives the same
# architecture with random weights, for contrast) at 160 px, a 64-wide decoder, no dropout
# (attention dropout doubles a CPU step and a short run does not overfit), fp32 on every machine
# (trainer.precision=32-true, below), channels-last, and a fixed number of steps with a cosine
# schedule over them: the same seed gives the same numbers on every rerun on one machine (other
# CPUs round differently).
defaults:
  - override /backbone: mini
  - override /task: res
  - override /data: synthetic_res

threads: 2
backbone:
  # 160 px, not 224 (the recipe until 2026-12-18): a step costs 0.27 s instead of 0.47 s (fp32,
  # 2 AVX2 cores; the mask is scored at each image's own size either way), and 1,800 steps at
  # 160 px reach the val mIoU of 1,000 at 224 (48.0 +- 0.5 against 48.0 +- 0.4, seeds 0-2) in
  # 530-564 s against 677-719 s (benchmarks/results/quickstart_mini.json, rows
  # etog@fp32_160px_1800 and etog@fp32).
  image_size: 160
  adapter_dropout: 0.0
task:
  model:
    dim: 64
    decoder_ffn_dim: 64
    decoder_dropout: 0.0
  optimizer:
    lr: 1.0e-3
  scheduler:
    name: cosine
    warmup_steps: 100
data:
  batch_size: 8
  eval_batch_size: 32
  synthetic:
    scenes: 800
trainer:
  max_steps: 1800
  max_epochs: 1000        # never the bound: max_steps is
  limit_val_batches: 12   # per-epoch validation on 384 sentences; the final test scores all of val
  # fp32 everywhere, not `auto`: one precision on every CPU keeps a seed's numbers apart only by the
  # kernels' rounding, and the README's figures are fp32's. (Chosen when fp32 was also the faster on
  # a 2-core AMX Xeon: 0.20-0.21 s a step against 0.24-0.27 s in bf16, quickstart_pace_amx.json;
  # since attention is kept in fp32 under bf16 training, bf16 is the faster there, 0.231 s against
  # 0.274 s, benchmarks/results/training_step_levers_etog.json: trainer.precision=bf16-mixed, but
  # it reached val mIoU 55.5 +- 1.0 against fp32's 56.6 +- 0.3 over seeds 0-2, so fp32 stays)
  precision: 32-true
channels_last: true
# Reuse each image's frozen-CLIP features up to the first fusion (stem, layer1, layer2) after its first
# sight: 0.91x a step here, the same numbers (training/frame_cache.py); a run keeps 584 images, 228 MiB
frame_cache_mb: 512
