# @package _global_
# ETRG-A: referring grasp synthesis on OCID-VLG (the release's recipe for RN50/RN101).
# Its default dataset is the real OCID-VLG; data=synthetic_ocid_vlg for the generated stand-in.
# (Global package so that it can choose that default; everything it sets is under `task:`.)
defaults:
  - override /data: ocid_vlg

task:
  name: rgs
  context_length: 20
  model:
    depth: true              # false: the paper's "w/o depth" rows (no depth branch, no depth tokens)
    depth_weights: imagenet  # ResNet-18 init: imagenet (torch hub cache or download; else random, warns), a path, or null
    depth_width: 64          # channels of the depth ResNet-18's first stage (64: the release; narrower is cheaper, random init)
    dim: 512
    decoder_layers: 3
    decoder_heads: 8
    decoder_ffn_dim: 512
    decoder_dropout: 0.1
    dice_weight: 0.1         # mask loss = BCE + 0.1 Dice
    grasp_weight: 1.0        # grasp maps: smooth-L1, weight 1 each (the release)
    mask_pos_weight: 1.0     # BCE weight of the object's pixels (1: the release)
    grasp_pos_weight: 1.0    # grasp-map L1 weight on the graspable region, target quality > 0.05 (1: the release)
    coord_features: false   # true: the fusion's merge conv also reads each cell's x, y (CRIS's CoordConv; not the release's)
  optimizer:
    name: adamw
    lr: 1.0e-4
    weight_decay: 0.01
  scheduler:
    name: poly               # polynomial decay per step
    power: 0.9
  metrics:
    threshold: 0.35          # mask foreground: prob > threshold
    precision_at: [0.5, 0.7, 0.9]
    jacquard:
      any_of: 5              # J@Any: any of the top 5 grasps
      rules: correct         # "release": its geometry (GT height 20, width <= 100, its angle gate, raster IoU)
      angle_threshold: 30.0
      iou_threshold: 0.25
    decode:
      threshold: 0.4         # quality peaks strictly above this
      min_distance: 2
      grasp_height: 20.0
    grasps_on_predicted_mask: false  # true: the quality map times the predicted mask's probability before the
                                     # peaks are taken (grasps rank by quality and by lying on the referred
                                     # object; false: the release's decoding)
    grasps_within_gt_mask: false   # true: decode grasps only on the ground-truth object, whatever the above
                                   # says (a diagnostic: the grasp head's J@1 when grounding is given)
  monitor: val/J@1
  monitor_mode: max
  # val J@1 counts sentences, so epochs tie (two of three quickstart runs at their best): the better mask
  # wins a tie (the release keeps the first of tied epochs; a higher J@1 always wins)
  monitor_tie_break: val/mIoU
  monitor_tie_break_mode: max
  visualise:
    samples: 4
