# Synthetic tabletop scenes written in the RefCOCO `refer` layout; generated on first use.
_target_: groundgrasp.data.datamodule.ReferringDataModule
root: ${paths.data_dir}/synthetic_res
dataset: synthetic_res
split_by: unc
image_dir: ${.root}/images/train2014   # relative: right wherever this config is placed (debug=smoke)
train_split: train
val_split: val
test_splits: [val, testA, testB]
batch_size: 8
eval_batch_size: 16
num_workers: 0
synthetic:            # how to generate it when it is missing
  scenes: 800         # the quickstart's size: one cached dataset serves both
  seed: 0
  width: 320
  height: 240
