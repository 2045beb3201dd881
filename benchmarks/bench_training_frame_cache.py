"""What `frame_cache_mb` saves per training step of a quickstart, measured in one process with the
two modes alternated, so that this machine's drifting pace (2-core cloud CPUs move by 1.4x within
minutes) falls on both alike.

The quickstart's own module and data are built (`experiment=quickstart` by default), the cache is
filled with every training image first (as it is after the first epoch: a run reuses 94.5% of
its lookups), and then `--rounds` rounds each run `--steps` real training steps (the data
loader's batches, forward, loss, backward, AdamW) with the cache and as many without, in
alternating order. It reports the median step of each mode, and the two parts of a step: the
cached part alone (`encode_image` on a batch) and the rest.

    python benchmarks/bench_training_frame_cache.py --out benchmarks/results/training_frame_cache.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import cpu_flags, cpu_model  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def compose(overrides: list[str]):
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from omegaconf import open_dict

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = hydra_compose(config_name="train", overrides=overrides)
    with open_dict(cfg):
        cfg.paths.output_dir = "/tmp/bench_training_frame_cache"
    return cfg


def batches(loader):
    while True:
        yield from loader


def quickstart_training(cfg):
    """The config's training module (in train mode), its training loader and an AdamW over its
    trainable parameters, as the benchmarks of a training step use them."""
    from groundgrasp.training.run import build_datamodule, build_module

    torch.manual_seed(0)
    torch.set_num_threads(int(cfg.threads))
    module = build_module(cfg)
    module.train()
    data = build_datamodule(cfg)
    data.prepare_data()
    data.setup("fit")
    opt = torch.optim.AdamW([p for p in module.parameters() if p.requires_grad], lr=1e-4)
    return module, data.train_dataloader(), opt


def training_step(module, opt, stream, bf16: bool) -> float:
    """One timed training step on the stream's next batch: forward (bf16 autocast or not), loss,
    backward, AdamW."""
    t0 = time.perf_counter()
    batch = next(stream)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        out = module(batch)
    loss = module.model.loss(out, batch)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--overrides", default="experiment=quickstart", help="space-separated Hydra overrides")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    warnings.filterwarnings("ignore")

    from groundgrasp.training.run import resolve_auto_precision

    overrides = a.overrides.split()
    cfg = compose(overrides)
    resolve_auto_precision(cfg)  # "auto": bf16 where the CPU has it, as a run would pick
    bf16 = str(cfg.trainer.precision).startswith("bf16")
    if not cfg.get("frame_cache_mb"):
        raise SystemExit(f"{a.overrides}: frame_cache_mb is 0 there; add frame_cache_mb=<MiB>")
    module, loader, opt = quickstart_training(cfg)
    cache = module.frame_cache
    encode = module.model.backbone.encode_image

    t = time.perf_counter()
    for batch in loader:  # fill the cache, as the first epoch does
        image = batch["image"].contiguous(memory_format=torch.channels_last) if module.channels_last else batch["image"]
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            cache.features(batch["image_path"], image, encode)
    fill_s = time.perf_counter() - t

    stream = batches(loader)

    def step() -> float:
        return training_step(module, opt, stream, bf16)

    times: dict[str, list[float]] = {"cached": [], "uncached": []}
    for _ in range(3):
        step()  # warm-up
    for r in range(a.rounds):
        order = ("cached", "uncached") if r % 2 == 0 else ("uncached", "cached")
        for mode in order:
            module.frame_cache = cache if mode == "cached" else None
            times[mode] += [step() for _ in range(a.steps)]
    module.frame_cache = cache

    sample = next(stream)["image"]
    if module.channels_last:
        sample = sample.contiguous(memory_format=torch.channels_last)
    enc = []
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        for _ in range(a.steps):
            t0 = time.perf_counter()
            encode(sample)
            enc.append(time.perf_counter() - t0)

    med = {m: statistics.median(v) for m, v in times.items()}
    steps = int(cfg.trainer.max_steps)
    result = {
        "machine": {"cpu": cpu_model(), "cpu_flags": cpu_flags(), "cores": torch.get_num_threads(), "torch": torch.__version__},
        "command": "python benchmarks/bench_training_frame_cache.py " + " ".join(sys.argv[1:]),
        "overrides": overrides, "precision": str(cfg.trainer.precision), "batch": int(cfg.data.batch_size),
        "image_size": int(cfg.backbone.image_size), "rounds": a.rounds, "steps_per_round": a.steps,
        "cache": {"images": len(cache), "mib": round(cache.bytes / 2**20, 1), "fill_s": round(fill_s, 1)},
        "step_s_median": {m: round(v, 4) for m, v in med.items()},
        "step_s_quartiles": {m: [round(q, 4) for q in statistics.quantiles(v, n=4)] for m, v in times.items()},
        "cached_over_uncached": round(med["cached"] / med["uncached"], 3),
        "encode_image_s_median": round(statistics.median(enc), 4),
        "training_s_saved_estimate": round(steps * (med["uncached"] - med["cached"]), 1),
        "training_steps": steps,
    }
    print(f"step: {med['cached']:.3f} s cached, {med['uncached']:.3f} s uncached ({result['cached_over_uncached']}x); "
          f"encode_image alone {result['encode_image_s_median']:.3f} s; over {steps} steps about "
          f"{result['training_s_saved_estimate']:.0f} s saved")
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
