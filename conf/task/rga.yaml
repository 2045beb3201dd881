# @package _global_
# ETRG-B: referring grasp affordance, learned by self-supervision in the pybullet simulator.
# Online rounds collect (observation, instruction, grasp, outcome) episodes with the current
# policy and train on them; the replay phase then fits all episodes for the recipe's epochs
# (trainer.max_epochs); the simulator evaluation runs the paper's three scenarios.
# (Global package so that it can choose its dataset and the heightmap's image size.)
defaults:
  - override /data: sim_episodes

backbone:
  image_size: 224            # the 224 x 224 heightmap, as VPG / CLIPort-style setups
trainer:
  max_epochs: 40             # replay epochs (the paper: 40)
task:
  name: rga
  context_length: 20
  model:
    depth: true              # false: the paper's "w/o depth" row
    depth_weights: imagenet
    depth_width: 64          # channels of the depth ResNet-18's first stage (64: the release; narrower is cheaper, random init)
    dim: 512
    decoder_layers: 3
    decoder_heads: 8
    decoder_ffn_dim: 512
    decoder_dropout: 0.1
    num_rotations: 6         # 30-degree steps
    head_channels: [64, 64, 64]
    head_dilations: [1, 2, 4]
    head_groups: 8
    label_radius: 0          # 0: only the executed pixel is supervised (VPG); > 0: a disc (ours)
    head_stride: 4           # the head scores rotated maps at 1/4 of the input resolution
    background_weight: 0.0   # > 0: untried (pixel, rotation) pairs count as weak failures (ours)
    coord_features: false   # true: the fusion's merge conv also reads each cell's x, y (CRIS's CoordConv; not the release's)
  online:
    rounds: 10               # 10 x 2,000 = 20,000 episodes (the paper: more than 20,000 triplets)
    episodes_per_round: 2000
    steps_per_round: 300
    batch_size: 32
    lr: 1.0e-4
    bf16: false              # bf16 autocast in the collection rounds (CPU); auto: where the CPU has bf16 arithmetic
    epsilon: [0.5, 0.1]      # exploration probability, from round 1 to the last (round 0 explores only)
    oracle_prob: 0.25        # exploration grasps across the object's narrow side this often
    attempts_per_scene: 3
    twin_scenes: 0.0         # fraction of collection scenes laid out like the test scenarios (3 identical instances)
    workers: 2               # collection processes
  optimizer:                 # the replay phase (the paper: AdamW 5e-5, polynomial decay)
    name: adamw
    lr: 5.0e-5
    weight_decay: 0.01
  scheduler:
    name: poly
    power: 0.9
  metrics: {}
  evaluation:
    scenarios: [absolute-4, absolute-7, relative-7]
    cases: 1600              # seeded cases per scenario (the paper: 1,600)
    seed: 1000
    baselines: true          # also the oracle (ground-truth mask) and random-object policies
    given_mask: false        # true: also the model restricted to the referred object's mask (affordance alone)
    pictures: 9
  monitor: val/loss
  monitor_mode: min
  visualise:
    samples: 0
