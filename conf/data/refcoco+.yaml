# refcoco+ (UNC splits) read from the layout the refer toolkit downloads; see data/README.md.
_target_: groundgrasp.data.datamodule.ReferringDataModule
root: ${paths.data_dir}/refer
dataset: refcoco+
split_by: unc
image_dir: ${paths.data_dir}/images/train2014
train_split: train
val_split: val
test_splits: [val, testA, testB]
batch_size: 16
eval_batch_size: 16
num_workers: 4
synthetic: null
