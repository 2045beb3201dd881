# Many GPUs and nodes on Lightning's own DDP (NCCL): python src/train.py trainer=ddp trainer.devices=4
# On SLURM: hydra/launcher=submitit_slurm sets one task per device (see the README cookbook).
defaults:
  - gpu

strategy: ddp
devices: auto
num_nodes: 1
sync_batchnorm: false   # the decoder's BatchNorms keep per-process statistics, as in a 1-GPU run
