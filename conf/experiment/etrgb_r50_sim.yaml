# @package _global_
# ETRG-B R50 in the simulator, the paper's recipe: online collection of 20,000 episodes
# (10 rounds), then 40 replay epochs, AdamW 5e-5, polynomial decay, batch 32; evaluated on 1,600
# seeded cases per scenario.
defaults:
  - override /backbone: r50
  - override /task: rga

task:
  model:
    depth: true
data:
  batch_size: 32
