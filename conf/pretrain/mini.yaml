# The recipe of the shipped mini CLIP (src/groundgrasp/backbones/weights/mini_clip.json records
# the exact command, seed and figures of the file). Sized for a 2-core CPU.
arch: mini
seed: 0
scenes: 2400            # training scenes of the pretraining stream (disjoint from every downstream scene)
heldout_scenes: 240     # the zero-shot check's scenes: the next indices of the stream
steps: 800
batch_size: 32          # scenes per step; every object of them gives a region-text pair
lr: 1.0e-3
weight_decay: 0.1
warmup_steps: 100
grad_clip: 1.0
image_sizes: [224, 160, 128]   # cycled per step: the quickstarts' sizes when it was made (ETOG 224 then, 160 since)
loss_weights: [1.0, 1.0, 1.0]  # scene caption, object description, referring expression
position_weight: 1.0           # the nine-way position term ("an object on the left", ...); 0 for the file shipped until 2026-12-21
relation_weight: 1.0           # the four-way relation term ("the mug to the left of the bowl", ...); 0 for the file shipped until 2026-12-21
bf16: auto                     # bf16 where the CPU computes it (the shipped file: bf16), else fp32: emulated bf16 was 12x slower a step (AVX2)
workers: 2
threads: 2
log_every: 50
