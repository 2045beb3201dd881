# @package _global_
# Any experiment end to end on this CPU in well under a minute, to check that it composes and runs:
#   python src/train.py -m 'experiment=glob(*)' debug=smoke
# Random weights (no download), 128 px, one process, two batches of everything, and the
# generated dataset of the experiment's format (synthetic RES or OCID-VLG, 16 scenes) read by the
# same loaders in place of the real one (training reads `smoke_data.<task>` when it is set).
# ETRG-B (task=rga): one online round of 8 episodes, 2 training steps, one replay epoch, one
# evaluation case per scenario.
defaults:
  - fast
  - /data@smoke_data.res: synthetic_res
  - /data@smoke_data.rgs: synthetic_ocid_vlg

backbone:
  weights: null
  image_size: 128
callbacks:
  checkpoint: null        # no checkpoints: RN50-size ones are ~0.4 GB each, times every experiment
trainer:
  enable_checkpointing: false
  accelerator: cpu
  devices: 1
  num_nodes: 1
  strategy: auto
  precision: 32-true
  max_time: null
task:
  online: {rounds: 1, episodes_per_round: 8, steps_per_round: 2, batch_size: 2, workers: 1}
  evaluation: {cases: 1, pictures: 1}
smoke_data:
  res:
    root: ${paths.data_dir}/smoke/synthetic_res
    synthetic: {scenes: 16}
    batch_size: 2
    eval_batch_size: 4
  rgs:
    root: ${paths.data_dir}/smoke/synthetic_ocid_vlg
    synthetic: {scenes: 16}
    batch_size: 2
    eval_batch_size: 4
