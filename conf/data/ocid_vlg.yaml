# OCID-VLG read from its released layout (see data/README.md); version: multiple, unique,
# novel-instances or novel-classes.
_target_: groundgrasp.data.datamodule.OCIDVLGDataModule
root: ${paths.data_dir}/OCID-VLG
version: multiple
train_split: train
val_split: val
test_splits: [test]
batch_size: 10
eval_batch_size: 16
num_workers: 4
with_depth: ${oc.select:task.model.depth,true}
synthetic: null
