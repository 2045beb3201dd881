_target_: lightning.Trainer
accelerator: cpu
devices: 1
precision: 32-true    # or bf16-mixed
max_epochs: 50
max_time: null        # e.g. "00:00:08:00" for a wall-clock budget
log_every_n_steps: 10
num_sanity_val_steps: 0
check_val_every_n_epoch: 1
deterministic: false
enable_model_summary: false
limit_train_batches: null
limit_val_batches: null
limit_test_batches: null
gradient_clip_val: null
