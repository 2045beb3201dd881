"""Scale and survive: DDP on two CPU processes, SIGKILL and resume, multiruns, the NaN guard."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest
from conftest import ROOT, compose, tiny_train_overrides

from groundgrasp.checkpoint import read_checkpoint

PY = sys.executable


def _run(entry: str, args: list[str], timeout: int = 600) -> subprocess.CompletedProcess:
    r = subprocess.run([PY, entry, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                       env={**os.environ, "PYTHONWARNINGS": "ignore"})
    assert r.returncode == 0, f"{entry} {' '.join(args)} failed:\n{r.stderr[-4000:]}"
    return r


def _metrics(run_dir) -> dict:
    return json.loads((run_dir / "metrics.json").read_text())


def test_two_process_ddp_gives_the_single_process_metrics(synthetic_root, tmp_path):
    args = tiny_train_overrides(synthetic_root, tmp_path) + ["trainer.limit_val_batches=null", "trainer.limit_test_batches=null",
                                                             "task.visualise.samples=0"]
    from groundgrasp.training.run import evaluate, train

    train(compose(args + ["test_after_training=false"], output_dir=tmp_path / "one"))  # in this process: no start-up
    ckpt = tmp_path / "one" / "checkpoints" / "last.ckpt"
    # the same checkpoint evaluated by one process and by two DDP processes (gloo): every split
    evaluate(compose(args + [f"ckpt_path={ckpt}"], config_name="eval", output_dir=tmp_path / "eval1"))
    _run("src/eval.py", args + [f"ckpt_path={ckpt}", "trainer=ddp_cpu", "threads=1", f"hydra.run.dir={tmp_path / 'eval2'}"])
    one = json.loads((tmp_path / "eval1" / "test_metrics.json").read_text())["splits"]
    two = json.loads((tmp_path / "eval2" / "test_metrics.json").read_text())["splits"]
    assert set(one) == set(two) == {"val", "testA", "testB"}
    for split in one:  # sums of per-process states: the same numbers (up to float summation order)
        for k, v in one[split].items():
            assert two[split][k] == pytest.approx(v, abs=1e-6), (split, k)
    # a DDP training run completes, rank 0 alone writes the run files and one adapter-only checkpoint
    _run("src/train.py", args + ["trainer=ddp_cpu", "threads=1", f"hydra.run.dir={tmp_path / 'ddp'}"])
    out = tmp_path / "ddp"
    assert (out / "metrics.json").is_file() and (out / "test_metrics.json").is_file()
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["best-epoch000.ckpt", "last.ckpt"]
    state = read_checkpoint(out / "checkpoints" / "last.ckpt")["state_dict"]
    assert not any(k.startswith("model.backbone.clip.") for k in state)


def test_sigkill_mid_epoch_then_resume_ends_like_an_uninterrupted_run(synthetic_root, tmp_path):
    args = tiny_train_overrides(synthetic_root, tmp_path) + ["trainer.max_epochs=3", "trainer.limit_train_batches=24",
                                                             "task.visualise.samples=0"]
    # (that a seed's rerun gives the same numbers is test_quickstart's; here only the interrupted run is compared)
    _run("src/train.py", args + [f"hydra.run.dir={tmp_path / 'whole'}"])

    cut = tmp_path / "cut"
    proc = subprocess.Popen([PY, "src/train.py", *args, f"hydra.run.dir={cut}"], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    last = cut / "checkpoints" / "last.ckpt"
    deadline = time.time() + 300
    while not last.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)  # into the second epoch
    os.kill(proc.pid, signal.SIGKILL)  # from this (separate) process
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert not (cut / "metrics.json").exists(), "the run finished before it was killed"
    assert read_checkpoint(last)["epoch"] < 2
    _run("src/train.py", args + [f"hydra.run.dir={cut}", "ckpt_path=last"])
    assert _metrics(cut) == _metrics(tmp_path / "whole")


def test_two_job_multirun_started_together_gets_two_complete_folders(synthetic_root, tmp_path):
    args = tiny_train_overrides(synthetic_root, tmp_path) + ["trainer.limit_train_batches=1", "trainer.limit_val_batches=1",
                                                             "task.visualise.samples=0"]
    _run("src/train.py", ["-m", *args, "task.optimizer.lr=1.0e-3,3.0e-4"])
    sweeps = list((tmp_path / "res" / "multiruns").iterdir())
    assert len(sweeps) == 1
    jobs = sorted(p.name for p in sweeps[0].iterdir() if p.is_dir())
    assert jobs == ["0_res_tiny", "1_res_tiny"]
    for job in jobs:
        assert (sweeps[0] / job / "metrics.json").is_file() and (sweeps[0] / job / "checkpoints" / "last.ckpt").is_file()
    from omegaconf import OmegaConf

    assert {OmegaConf.load(sweeps[0] / j / "config.yaml").task.optimizer.lr for j in jobs} == {1.0e-3, 3.0e-4}


def test_non_finite_loss_stops_the_run_naming_step_and_batch(synthetic_root, tmp_path, monkeypatch):
    from groundgrasp.models.etog import ETOG
    from groundgrasp.training.run import train

    calls = {"n": 0}
    real = ETOG.weighted_loss  # what training_step sums its loss terms with

    def poisoned(self, terms):
        loss = real(self, terms)
        calls["n"] += 1
        return loss * float("nan") if calls["n"] == 2 else loss

    monkeypatch.setattr(ETOG, "weighted_loss", poisoned)
    cfg = compose(tiny_train_overrides(synthetic_root, tmp_path), output_dir=tmp_path / "nan")
    with pytest.raises(FloatingPointError, match=r"non-finite training loss nan at global step 1 \(epoch 0, batch 1\)"):
        train(cfg)


def test_slurm_launcher_ties_tasks_per_node_to_devices():
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = hydra_compose("train", overrides=["hydra/launcher=slurm", "trainer=ddp", "trainer.devices=4", "trainer.num_nodes=2"],
                            return_hydra_config=True)
    launcher = cfg.hydra.launcher
    assert launcher._target_.endswith("SlurmLauncher")
    assert (launcher.tasks_per_node, launcher.gpus_per_node, launcher.nodes) == (4, 4, 2)
    assert cfg.trainer.strategy == "ddp"


EXPERIMENTS = sorted(p.stem for p in (ROOT / "conf" / "experiment").glob("*.yaml"))
SMOKE = ["debug=smoke", "threads=2", "logger=none"]


def _smoke_groups() -> list[list[str]]:
    """The experiments grouped by their debug=smoke config with the dataset set aside.

    Under debug=smoke every experiment reads the generated dataset of its task's format, so the
    ETOG rows of one backbone (RefCOCO, RefCOCO+, RefCOCOg) run the very same job; one run per group
    covers them. A new experiment with anything else of its own forms a group of its own."""
    from omegaconf import OmegaConf

    groups: dict[str, list[str]] = {}
    for name in EXPERIMENTS:
        cfg = OmegaConf.to_container(compose([f"experiment={name}", *SMOKE]), resolve=False)
        cfg.pop("data")
        groups.setdefault(json.dumps(cfg, sort_keys=True, default=str), []).append(name)
    return list(groups.values())


def test_every_experiment_composes_for_its_real_dataset(tmp_path):
    """Each experiment as a user runs it (its real dataset, weights and trainer, no smoke): every
    value resolves, its data module, callbacks and loggers instantiate, and its trainer and model
    name classes that exist. The smoke runs replace data=..., so this is where each experiment's
    own dataset config is checked."""
    import hydra
    from omegaconf import OmegaConf

    from groundgrasp.training.run import _callbacks, _loggers, build_datamodule, model_config

    for name in EXPERIMENTS:
        cfg = compose([f"experiment={name}", f"paths.log_dir={tmp_path / 'logs'}"], output_dir=tmp_path / name)
        OmegaConf.resolve(cfg)
        dm = build_datamodule(cfg)
        assert type(dm) is hydra.utils.get_class(cfg.data._target_), name
        hydra.utils.get_class(cfg.trainer._target_)
        assert _callbacks(cfg), name
        _loggers(cfg)  # instantiates each configured logger: a bad one raises here
        model = model_config(cfg)
        assert model["task"] == cfg.task.name and model["backbone"]["name"] == cfg.backbone.name, name
        if name.startswith("etog_"):  # the row's dataset is the one in its name
            want = name.split("_", 2)[2].replace("refcoco_plus", "refcoco+")
            assert cfg.data.dataset == want, (name, cfg.data.dataset)


@pytest.mark.slow
def test_a_multirun_over_every_experiment_runs_with_debug_smoke(tmp_path):
    groups = _smoke_groups()
    assert sum(map(len, groups)) == len(EXPERIMENTS) >= 15
    assert ["etog_r50_refcoco", "etog_r50_refcoco_plus", "etog_r50_refcocog"] in groups  # the grouping groups
    chosen = [g[0] for g in groups]
    _run("src/train.py", ["-m", f"experiment={','.join(chosen)}", *SMOKE, f"paths.log_dir={tmp_path / 'logs'}",
                          f"paths.data_dir={tmp_path / 'data'}"], timeout=1800)
    done = sorted((tmp_path / "logs").glob("*/multiruns/*/*/metrics.json"))
    assert len(done) == len(chosen)
    from omegaconf import OmegaConf

    ran = set()
    for m in done:
        cfg = OmegaConf.load(m.parent / "config.yaml")
        ran.add((cfg.task.name, cfg.backbone.name))
        metrics = json.loads(m.read_text())
        if cfg.task.name == "rga":  # evaluated in the simulator: success per policy and scenario
            assert "test/model/average/success" in metrics and "test/oracle/average/success" in metrics
            continue
        assert any(k.startswith("test/") and k.endswith("/mIoU") for k in metrics)
        assert cfg.task.name != "rgs" or any(k.endswith("/J@1") for k in metrics)
    assert {("res", "r50"), ("res", "r101"), ("res", "vitb16"), ("rgs", "r50"), ("rgs", "r101"), ("res", "mini"), ("rgs", "mini"),
            ("rga", "r50"), ("rga", "mini")} <= ran
    assert not list((tmp_path / "logs").glob("**/*.ckpt"))  # debug=smoke writes no checkpoints
