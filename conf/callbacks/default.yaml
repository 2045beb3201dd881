checkpoint:
  _target_: groundgrasp.training.checkpointing.BestAndLastCheckpoint  # last.ckpt after every epoch (Lightning 2.6 only with a new best)
  dirpath: ${paths.output_dir}/checkpoints
  filename: "best-epoch{epoch:03d}"
  auto_insert_metric_name: false
  monitor: ${task.monitor}
  mode: ${task.monitor_mode}
  tie_break: ${oc.select:task.monitor_tie_break,null}          # equal monitor scores: the better of this wins
  tie_break_mode: ${oc.select:task.monitor_tie_break_mode,max}
  save_last: true
  save_top_k: 1
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step
pictures:
  _target_: groundgrasp.visualise.ValidationPictures
  samples: ${task.visualise.samples}
pace:
  _target_: groundgrasp.training.pace.PaceReport  # prints, a few steps in, how long the remaining steps will take here
  skip: 5
  steps: 20
