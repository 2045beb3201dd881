# Collected grasp episodes (groundgrasp.sim.collect) replayed for ETRG-B. task=rga collects them
# online into <run>/episodes; `episodes` adds folders of earlier collections to the replay.
_target_: groundgrasp.data.episodes.EpisodeDataModule
episodes: []
batch_size: 32
eval_batch_size: 64
num_workers: 0
val_fraction: 0.05
lifted_region: false  # true: the whole lifted object (what vanished from the view) takes the label (ours)
