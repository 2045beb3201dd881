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
# MiB of training frames kept decoded and letterboxed after their first read (0: read every time;
# per data loader worker; ~0.43 MiB a frame at 160 px with depth, ~2.9 MiB at 416)
decode_cache_mb: 0
synthetic: null
