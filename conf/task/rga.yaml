# Placeholder: task=rga composes; its model and training arrive with their own issue.
name: rga
context_length: 20
implemented: false
model: {}
optimizer: {name: adamw, lr: 1.0e-4, weight_decay: 0.01}
scheduler: {name: poly, power: 0.9}
metrics: {}
monitor: val/loss
monitor_mode: min
visualise: {samples: 0}
