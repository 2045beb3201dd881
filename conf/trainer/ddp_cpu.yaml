# DDP on CPU processes (gloo): what the tests run to check multi-process behaviour without a GPU.
#   python src/train.py trainer=ddp_cpu trainer.devices=2
defaults:
  - cpu

strategy:
  _target_: lightning.pytorch.strategies.DDPStrategy
  process_group_backend: gloo
devices: 2
num_nodes: 1
