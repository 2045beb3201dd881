# @package _global_
# ETRG-B learnt by self-supervision in the simulator, on a 2-core CPU in 10-45 minutes (fp32: 626 s to
# 2,675 s on one AMD EPYC model, whose speed drifts by hours; 672 s in bf16 on a Xeon with AMX; about
# an hour, estimated from its step and episode costs, on the slowest 2-core EPYC seen):
#   python src/train.py experiment=quickstart_rga           (task.model.depth=true: with depth)
# Online rounds of collection (2 processes) and training, a short replay, then the three
# scenarios on 50 seeded cases each next to the oracle and random-object baselines.
# Chosen for the budget: the mini CLIP pretrained here (backbone=mini, frozen) on the heightmap resized to
# 128 px, a 64-wide decoder and a 32-wide affordance head, bf16 autocast, no dropout, w/o depth (the depth branch's full-resolution ResNet-18
# triples a step), a supervised disc of 4 px around the executed pixel (the paper's VPG-style
# loss supervises the pixel alone: too sparse for minutes of training), learning rate 1e-3.
defaults:
  - override /backbone: mini
  - override /task: rga

threads: 2
backbone:
  image_size: 128
  adapter_dropout: 0.0
task:
  model:
    depth: false
    depth_weights: null
    dim: 64
    decoder_ffn_dim: 64
    decoder_dropout: 0.0
    label_radius: 4
    background_weight: 0.05       # untried grasps as weak failures: the argmax goes where grasps worked
    head_channels: [32, 32, 32]   # the head runs on 6 rotations x batch canvases: a third of the default cost
  online:
    rounds: 5
    episodes_per_round: 400
    steps_per_round: 150
    batch_size: 16
    lr: 1.0e-3
    epsilon: [0.5, 0.2]
    # Half the collection scenes laid out like the test scenarios (three identical instances of
    # the target's category): ordinary scenes rarely need a position word. Over seeds 0-2 (fp32)
    # grounding 35.1 +- 5.1 against 28.4 +- 1.5 with 0 (benchmarks/QUICKSTARTS.md, the ETRG-B paragraphs).
    twin_scenes: 0.5
    bf16: auto          # bf16 autocast in the collection rounds where the CPU has bf16 arithmetic
  optimizer:
    lr: 3.0e-4
  evaluation:
    cases: 50
    pictures: 6
data:
  batch_size: 16
trainer:
  max_epochs: 1
  precision: auto        # bf16-mixed on a CPU with AMX / AVX-512 BF16 (or a GPU), else 32-true
