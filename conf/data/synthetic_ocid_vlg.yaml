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
synthetic:            # how to generate it when it is missing
  scenes: 300
  seed: 0
