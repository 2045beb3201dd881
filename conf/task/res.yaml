# ETOG: referring expression segmentation (the release's recipe for RN50/RN101).
name: res
context_length: 17
model:
  dim: 512
  decoder_layers: 3
  decoder_heads: 8
  decoder_ffn_dim: 512
  decoder_dropout: 0.1
  loss: bce_dice        # the release; "bce" is the paper's variant
  mask_pos_weight: 1.0  # the BCE's weight on the object's pixels (1: the release)
  coord_features: false   # true: the fusion's merge conv also reads each cell's x, y (CRIS's CoordConv; not the release's)
optimizer:
  name: adamw           # the paper says Adam
  lr: 5.0e-5
  weight_decay: 0.01
scheduler:
  name: multistep
  milestones: [30]
  gamma: 0.1
metrics:
  threshold: 0.35
  precision_at: [0.5, 0.7, 0.9]
monitor: val/mIoU
monitor_mode: max
visualise:
  samples: 4            # validation samples drawn per epoch (0: none)
