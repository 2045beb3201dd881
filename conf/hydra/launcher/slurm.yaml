# @package hydra.launcher
# SLURM through hydra-submitit-launcher (pip install -e ".[slurm]"): each job of a (multi)run is
# one SLURM job of trainer.num_nodes nodes x trainer.devices tasks, one task per device, which
# Lightning's DDP picks up from the SLURM environment. Example:
#   python src/train.py -m hydra/launcher=slurm trainer=ddp trainer.devices=4 trainer.num_nodes=2 \
#       experiment=etog_r50_refcoco hydra.launcher.partition=gpu
defaults:
  - submitit_slurm

nodes: ${trainer.num_nodes}
tasks_per_node: ${trainer.devices}
gpus_per_node: ${trainer.devices}
cpus_per_task: 8
mem_gb: 64
timeout_min: 2880
partition: null
account: null
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
