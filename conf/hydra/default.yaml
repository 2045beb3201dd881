# Run folders are named to the microsecond plus the task and backbone, so that jobs started
# together (a multirun, two shells) never share one.
run:
  dir: ${paths.log_dir}/${task.name}/runs/${now:%Y-%m-%d_%H-%M-%S-%f}_${task.name}_${backbone.name}
sweep:
  dir: ${paths.log_dir}/${task.name}/multiruns/${now:%Y-%m-%d_%H-%M-%S-%f}
  subdir: ${hydra.job.num}_${task.name}_${backbone.name}
job:
  chdir: false
