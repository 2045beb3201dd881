# @package _global_
# A few batches of everything, for smoke tests: python src/train.py debug=fast
trainer:
  max_epochs: 1
  limit_train_batches: 2
  limit_val_batches: 2
  limit_test_batches: 2
  log_every_n_steps: 1
