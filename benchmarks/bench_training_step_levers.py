"""What the fp32 attention kernel (modules/attention.py) and the decoded-frame cache
(`data.decode_cache_mb`) save per training step of a quickstart, and what bf16 buys over fp32,
measured in one process with the modes alternated, so that this machine's drifting pace falls on
all alike.

Part 1, the attention kernel alone: `scaled_dot_product_attention` forward + backward (and forward
alone) on the shapes the quickstarts' attention layers give it (batch 8, 160 px), in fp32 and in
bf16, with the config's threads.

Part 2, whole training steps (the data loader's batches, forward, loss, backward, AdamW) of the
quickstart's own module and data (`experiment=quickstart_rgs` by default), `--rounds` rounds of
`--steps` steps per mode, in rotating order:
- `bf16`: bf16 autocast, attention in fp32 where gradients flow, the decoded-frame and
  image-feature caches as the config sets them (ETRG-A's quickstart on a CPU with bf16);
- `bf16_attention`: the same with the attention kernel left in bf16 (before 2026-12-21);
- `no_decode_cache`: the same with every frame read from disk again;
- `fp32`: no autocast (the ETOG quickstart's precision).
Caches are filled first (every training image read once), as after a run's first epoch.

    python benchmarks/bench_training_step_levers.py --out benchmarks/results/training_step_levers_rgs.json
    python benchmarks/bench_training_step_levers.py --overrides "experiment=quickstart" --out ...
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
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_training_frame_cache import batches, compose, quickstart_training, training_step  # noqa: E402
from machine import cpu_flags, cpu_model  # noqa: E402

# (q, k) shapes of the quickstarts' attention calls at batch 8, 160 px (profiled): the decoder's
# pixel-word cross- and self-attention (8 heads of 8), the adapter's joint attention over depth,
# pixels and words (4 heads of 16), the frozen CLIP's dense attention pool (16 heads of 64)
KERNEL_SHAPES = {
    "decoder cross-attention": ((8, 8, 100, 8), (8, 8, 20, 8)),
    "decoder self-attention": ((8, 8, 100, 8), (8, 8, 100, 8)),
    "adapter, with depth": ((8, 4, 220, 16), (8, 4, 220, 16)),
    "attention pool": ((8, 16, 25, 64), (8, 16, 25, 64)),
}


def time_kernel(q_shape, k_shape, dtype, backward: bool, reps: int = 30) -> float:
    q = torch.randn(q_shape, dtype=dtype, requires_grad=backward)
    k = torch.randn(k_shape, dtype=dtype, requires_grad=backward)
    v = torch.randn(k_shape, dtype=dtype, requires_grad=backward)
    times = []
    for _ in range(reps + 5):
        t = time.perf_counter()
        with torch.set_grad_enabled(backward):
            out = F.scaled_dot_product_attention(q, k, v)
            if backward:
                out.sum().backward()
        times.append(time.perf_counter() - t)
    return statistics.median(times[5:])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--overrides", default="experiment=quickstart_rgs", help="space-separated Hydra overrides")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    warnings.filterwarnings("ignore")

    from groundgrasp.modules import attention

    overrides = a.overrides.split()
    cfg = compose(overrides)
    torch.set_num_threads(int(cfg.threads))

    kernels = {}
    for name, (qs, ks) in KERNEL_SHAPES.items():
        kernels[name] = {"q": list(qs), "k": list(ks)} | {
            f"{d}_{part}_ms": round(1e3 * time_kernel(qs, ks, getattr(torch, d), part == "fwd_bwd"), 3)
            for part in ("fwd_bwd", "fwd") for d in ("float32", "bfloat16")}
        print(name, kernels[name])

    module, loader, opt = quickstart_training(cfg)
    dataset = loader.dataset
    frames = getattr(dataset, "_frames", None)
    budget = getattr(dataset, "decode_cache_bytes", 0)
    stream = batches(loader)
    fp32_wanted = attention._fp32_backward_wanted

    def step(bf16: bool) -> float:
        return training_step(module, opt, stream, bf16)

    def run(mode: str) -> list[float]:
        attention._fp32_backward_wanted = (lambda *t: False) if mode == "bf16_attention" else fp32_wanted
        if frames is not None:  # with a budget of 0 nothing read in this mode is kept
            dataset._frames = {} if mode == "no_decode_cache" else frames
            dataset.decode_cache_bytes = 0 if mode == "no_decode_cache" else budget
        module.frame_cache = caches[mode != "fp32"]
        try:
            return [step(mode != "fp32") for _ in range(a.steps)]
        finally:
            attention._fp32_backward_wanted = fp32_wanted
            if frames is not None:
                dataset._frames, dataset.decode_cache_bytes = frames, budget
            module.frame_cache = caches[True]

    t = time.perf_counter()
    for _ in range(len(loader)):  # fill the caches, as a run's first epoch does (and warm up)
        step(True)
    fill_s = time.perf_counter() - t
    caches = {True: module.frame_cache, False: None}  # the image-feature cache holds bf16 features
    if module.frame_cache is not None:  # and one of fp32 features for the fp32 mode
        from groundgrasp.training.frame_cache import ImageFeatureCache

        caches[False] = ImageFeatureCache(module.frame_cache.max_bytes)
        for batch in loader:
            image = batch["image"].contiguous(memory_format=torch.channels_last) if module.channels_last else batch["image"]
            caches[False].features(batch["image_path"], image, module.model.backbone.encode_image)
    modes = ["bf16", "bf16_attention", "no_decode_cache", "fp32"]
    if frames is None:
        modes.remove("no_decode_cache")
    times: dict[str, list[float]] = {m: [] for m in modes}
    for r in range(a.rounds):
        for mode in modes[r % len(modes):] + modes[: r % len(modes)]:
            times[mode] += run(mode)
    med = {m: statistics.median(v) for m, v in times.items()}
    result = {
        "machine": {"cpu": cpu_model(), "cpu_flags": cpu_flags(), "cores": torch.get_num_threads(), "torch": torch.__version__},
        "command": "python benchmarks/bench_training_step_levers.py " + " ".join(sys.argv[1:]),
        "overrides": overrides, "batch": int(cfg.data.batch_size), "image_size": int(cfg.backbone.image_size),
        "rounds": a.rounds, "steps_per_round": a.steps, "fill_epoch_s": round(fill_s, 1),
        "attention_kernel": kernels,
        "step_s_median": {m: round(v, 4) for m, v in med.items()},
        "step_s_quartiles": {m: [round(q, 4) for q in statistics.quantiles(v, n=4)] for m, v in times.items()},
        "over_bf16": {m: round(v / med["bf16"], 3) for m, v in med.items()},
    }
    print("median step:", ", ".join(f"{m} {v:.3f} s" for m, v in med.items()))
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
