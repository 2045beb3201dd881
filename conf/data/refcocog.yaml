# RefCOCOg, UMD splits (val, test), from the refer toolkit layout; see data/README.md.
_target_: groundgrasp.data.datamodule.ReferringDataModule
root: ${paths.data_dir}/refer
dataset: refcocog
split_by: umd
image_dir: ${paths.data_dir}/images/train2014
train_split: train
val_split: val
test_splits: [val, test]
batch_size: 16
eval_batch_size: 16
num_workers: 4
synthetic: null
