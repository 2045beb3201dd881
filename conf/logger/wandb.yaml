# WANDB_MODE=offline works without a network; `wandb sync` uploads later.
wandb:
  _target_: lightning.pytorch.loggers.WandbLogger
  save_dir: ${paths.output_dir}
  project: groundgrasp
  name: ${task.name}_${backbone.name}
  log_model: false
