# Synthetic tabletop scenes written in OCID-VLG's released layout (640x480 RGB-D, instance masks,
# grasp rectangles, refer/<version>/*.json); generated on first use.
_target_: groundgrasp.data.datamodule.OCIDVLGDataModule
root: ${paths.data_dir}/synthetic_ocid_vlg
version: multiple
train_split: train
val_split: val
test_splits: [val, test]
batch_size: 8
eval_batch_size: 16
num_workers: 0
with_depth: ${oc.select:task.model.depth,true}
# MiB of training frames kept decoded and letterboxed after their first read (0: read every time;
# per data loader worker; ~0.43 MiB a frame at 160 px with depth, ~2.9 MiB at 416)
decode_cache_mb: 0
synthetic:            # how to generate it when it is missing
  scenes: 300
  seed: 0
