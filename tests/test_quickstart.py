"""The quickstarts run on the shipped mini CLIP for a fixed number of steps: one seed, one result."""

import json

import pytest
from conftest import compose

from groundgrasp.training.run import train


def _short(experiment: str, root, tmp, steps: int) -> list[str]:
    return [
        f"experiment={experiment}", f"data.root={root}", "data.synthetic.scenes=" + ("24" if experiment == "quickstart" else "16"),
        "data.batch_size=4", "data.eval_batch_size=8", f"trainer.max_steps={steps}", "trainer.limit_val_batches=1",
        "trainer.limit_test_batches=2", "logger=none", f"paths.log_dir={tmp}", "task.visualise.samples=0",
        "task.scheduler.warmup_steps=2", "backbone.image_size=128",
    ]


@pytest.mark.parametrize("experiment", ["quickstart", "quickstart_rgs"])
def test_quickstart_is_step_bounded_and_reproducible(experiment, synthetic_root, synthetic_ocid_root, tmp_path):
    root = synthetic_root if experiment == "quickstart" else synthetic_ocid_root
    cfg = compose(_short(experiment, root, tmp_path, 6), output_dir=tmp_path / "a")
    assert cfg.backbone.name == "mini" and cfg.backbone.weights == "bundled"
    assert cfg.trainer.max_time is None and cfg.task.scheduler.get("time_budget_s") is None, "a wall-clock schedule is back"
    # the ETOG quickstart runs fp32 on every CPU: its README figures are fp32's (README "Two commands", "Precision")
    assert experiment != "quickstart" or cfg.trainer.precision == "32-true"
    # ETRG-A tests the checkpoint of best validation J@1, as the release keeps its best_jindex_model
    assert experiment != "quickstart_rgs" or (cfg.task.monitor, cfg.task.monitor_mode) == ("val/J@1", "max")
    # ... the better val mask winning a tie (J@1 counts sentences, so epochs tie), in the callback it builds
    assert experiment != "quickstart_rgs" or (cfg.callbacks.checkpoint.tie_break, cfg.callbacks.checkpoint.tie_break_mode) == ("val/mIoU", "max")
    assert experiment != "quickstart" or cfg.callbacks.checkpoint.tie_break is None
    # ... validated on all of val every epoch: a 128-sentence J@1 is too noisy to pick by
    assert experiment != "quickstart_rgs" or compose([f"experiment={experiment}"]).trainer.limit_val_batches == 1.0
    # ... and its grasps decoded on the object it grounds (the runs below take that path end to end)
    assert experiment != "quickstart_rgs" or cfg.task.metrics.grasps_on_predicted_mask is True
    assert cfg.frame_cache_mb > 0  # the frozen CLIP's image prefix is reused per image: the runs below use it
    runs = []
    for name in ("a", "b"):
        cfg = compose(_short(experiment, root, tmp_path, 6), output_dir=tmp_path / name)
        _, objects = train(cfg)
        assert objects["trainer"].global_step == 6
        runs.append(json.loads((tmp_path / name / "test_metrics.json").read_text())["splits"])
    assert runs[0] == runs[1]
    record = json.loads((tmp_path / "a" / "run_record.json").read_text())
    assert record["backbone_identity"]["weights"] == "bundled" and record["backbone_identity"]["sha256"]


def test_quickstart_rga_runs_on_the_mini_clip():
    cfg = compose(["experiment=quickstart_rga"])
    assert cfg.backbone.name == "mini" and cfg.backbone.weights == "bundled"
    assert cfg.task.online.twin_scenes == 0.5  # half the collection scenes laid out like the test scenes
    assert cfg.trainer.get("max_time") is None


def test_validation_slice_does_not_change_what_trains(synthetic_ocid_root, tmp_path):
    """The ETRG-A quickstart's checkpoint rule was compared by scoring one run's every epoch
    (benchmarks/checkpoint_selection.py): that holds only if the validation slice leaves training alone."""
    import torch

    weights = []
    for name, val_batches in (("a", 1), ("b", 2)):  # the small val split has 2 batches of 8
        overrides = [o for o in _short("quickstart_rgs", synthetic_ocid_root, tmp_path, 6) if not o.startswith("trainer.limit_val")]
        cfg = compose([*overrides, f"trainer.limit_val_batches={val_batches}", "trainer.limit_train_batches=2"],
                      output_dir=tmp_path / name)
        _, objects = train(cfg)
        assert objects["trainer"].current_epoch == 3 and objects["trainer"].num_val_batches[0] == val_batches
        weights.append(torch.load(tmp_path / name / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)["state_dict"])
    assert weights[0].keys() == weights[1].keys()
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
