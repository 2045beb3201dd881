# @package _global_
# ETRG-A on the bundled synthetic OCID-VLG, on a 2-core CPU (README, "What the quickstarts reach"):
#   python src/train.py experiment=quickstart_rgs            (task.model.depth=false: w/o depth)
# As the ETOG quickstart: the mini CLIP pretrained here (backbone=mini, frozen), a 64-wide decoder,
# no dropout, bf16 autocast where the CPU has bf16 arithmetic (else fp32: trainer.precision=auto),
# channels-last, a cosine schedule over a fixed number of steps; at 160 px. The depth branch is the
# release's ResNet-18 (stride-1 first conv) at a quarter of its width (task.model.depth_width=16):
# at full width it cost 5x the rest of a training step (3.4 vs 0.56 s per batch, fp32, 2 cores), at
# width 16 0.6x; 900 steps at width 16 gave test J@1 22.8 where 450 at width 64 gave 8.8 (seed 0).
# The mask loss with the Dice term at weight 1 (as ETOG; the release's 0.1 leaves the mask empty
# for the first epochs of a short run). The referred object covers 0.7% of a frame: with the
# release's unweighted losses a 450-step run predicts "no object" everywhere (test mIoU and J@1
# 0.0), so the object's pixels weigh 50x in the mask BCE and in the grasp maps' L1
# (mask_pos_weight, grasp_pos_weight; README, "Grasp synthesis"). Six epochs of 225 batches, so
# the last step is validated and can be the checkpoint that is tested; the checkpoint tested is the
# task's: the best validation J@1 (the release keeps its best_jindex_model the same way; until
# 2026-12-22 this recipe kept the lowest validation loss instead). 1,350 steps since
# 2026-12-21 (900 before): a bf16 step became about 0.6x (0.59 -> 0.37 s; attention in fp32 where its bf16 CPU backward was
# slow, modules/attention.py; the frames read from disk once, data.decode_cache_mb), and the
# 1.5x steps fit in the same 10 minutes at the 2-core AMX Xeon's usual pace (7.1-8.2 min; 12.9 in its
# slow period of 2026-12-22). The depth encoder starts
# from random weights (no ImageNet download is attempted; none fits width 16).
defaults:
  - override /backbone: mini
  - override /task: rgs
  - override /data: synthetic_ocid_vlg

threads: 2
backbone:
  image_size: 160
  adapter_dropout: 0.0
task:
  model:
    depth_weights: null
    depth_width: 16
    dice_weight: 1.0
    mask_pos_weight: 50.0
    grasp_pos_weight: 50.0
    dim: 64
    decoder_ffn_dim: 64
    decoder_dropout: 0.0
  metrics:
    # grasps ranked by quality x the predicted mask's probability (the release: quality alone). Every
    # epoch of the 6 fp32 EPYC runs rescored (benchmarks/checkpoint_selection.py --extra): test J@1
    # 30.2 +- 0.6 with depth (29.9 +- 0.8 as the release decodes), 23.8 +- 9.8 w/o (21.9 +- 11.1)
    grasps_on_predicted_mask: true
  optimizer:
    lr: 1.0e-3
  scheduler:
    name: cosine
    warmup_steps: 100
data:
  batch_size: 8
  decode_cache_mb: 128  # the 218 training frames read from disk once (about 90 MiB): an item 10 ms -> ~2 ms
  eval_batch_size: 32
  synthetic:
    scenes: 300
trainer:
  max_steps: 1350
  max_epochs: 1000        # never the bound: max_steps is
  limit_train_batches: 225  # 6 epochs of 225 (of the 264 batches of 2,111 sentences): each validated
  # every epoch validated on all 261 val sentences (9 batches; 128 until 2026-12-23): the checkpoint is picked by
  # val J@1, whose sampling spread on 128 sentences (~4 points at J@1 0.3) was as large as an epoch's gain;
  # the 5 more batches of 32 cost ~14 s an epoch, ~80 s a run (2.9 s a batch in fp32 on a 2-core AVX2 EPYC)
  limit_val_batches: 1.0
  precision: auto        # bf16-mixed on a CPU with AMX / AVX-512 BF16 (or a GPU), else 32-true
channels_last: true
# Reuse each image's frozen-CLIP features up to the first fusion after its first sight (the depth branch
# trains, so it runs every step): the same numbers, 0.98x a step (training/frame_cache.py); 43 MiB in bf16
frame_cache_mb: 256
