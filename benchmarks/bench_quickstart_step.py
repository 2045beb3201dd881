"""What one training step of each quickstart costs on this machine, and so about how long its
training will take here: a minute of measuring instead of half an hour of waiting.

Each quickstart's model is built from its own experiment config (mini CLIP architecture, random
weights: the cost is the same), given one random batch of the config's size, and timed over
`--steps` training steps (forward, loss, backward, AdamW) after `--warmup` untimed ones, in fp32
with the config's threads. The training estimate is the run's step count times the median step;
validation, testing, data generation and (ETRG-B) the simulator's collection come on top.

It also counts a step's floating-point work (forward and backward: the convolutions' and matrix
products' multiply-adds x 2, `torch.utils.flop_counter`) and times this machine's fp32 matrix
product with the same threads: the step's achieved GFLOP/s against that rate, and the training
time the run could not beat here at that rate (its steps x GFLOP / the rate). For
ETRG-B the rotated affordance head is also timed alone at the config's width and at narrower
ones (it scores 6 rotations x batch canvases, most of a step's multiply-adds).

    python benchmarks/bench_quickstart_step.py --out benchmarks/results/quickstart_step.json
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compute_bound import gemm_rate  # noqa: E402
from machine import cpu_flags, cpu_model  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
QUICKSTARTS = {  # name: experiment overrides
    "etog": ["experiment=quickstart"],
    "etrga_depth": ["experiment=quickstart_rgs"],
    "etrga_no_depth": ["experiment=quickstart_rgs", "task.model.depth=false"],
    "etrgb": ["experiment=quickstart_rga"],
}


def compose(overrides: list[str]):
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return hydra_compose(config_name="train", overrides=[*overrides, "backbone.weights=null"])


def training_steps(cfg) -> int:
    """The steps the run trains for (ETRG-B: its online rounds' steps; the replay epoch is
    counted apart, since its length depends on the episodes collected)."""
    if cfg.task.name == "rga":
        return int(cfg.task.online.rounds) * int(cfg.task.online.steps_per_round)
    return int(cfg.trainer.max_steps)


def random_batch(cfg, model, batch_size: int) -> tuple[tuple, dict]:
    g = torch.Generator().manual_seed(0)
    size, context = int(cfg.backbone.image_size), int(cfg.backbone.context_length)
    image = torch.randn(batch_size, 3, size, size, generator=g)
    tokens = torch.randint(1, 400, (batch_size, context), generator=g)
    depth = torch.rand(batch_size, 1, size, size, generator=g) if getattr(model, "use_depth", False) else None
    mask = (torch.rand(batch_size, 1, size, size, generator=g) > 0.97).float()
    if cfg.task.name == "res":
        return (image, tokens), {"mask": mask}
    if cfg.task.name == "rgs":
        return (image, tokens, depth), {"mask": mask, "grasp_maps": mask.repeat(1, 4, 1, 1) * 0.5}
    labels = {"pixel": torch.randint(8, size - 8, (batch_size, 2), generator=g),
              "rotation": torch.randint(0, 6, (batch_size,), generator=g),
              "label": torch.randint(0, 2, (batch_size,), generator=g).float()}
    return (image, tokens, depth), labels


def time_steps(step, warmup: int, steps: int) -> list[float]:
    for _ in range(warmup):
        step()
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        step()
        times.append(time.perf_counter() - t)
    return times


@functools.cache
def gemm_gflops(threads: int) -> float:
    """This machine's fp32 rate on a 1,024-wide matrix product with `threads` threads, GFLOP/s:
    about the most a step's convolutions and matrix products reach here (timed once per thread
    count, before that count's first step is timed)."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return 2 * gemm_rate(1024, 15) / 1e9  # gemm_rate counts multiply-adds
    finally:
        torch.set_num_threads(before)


def step_gflop(step) -> float:
    """GFLOP of one call of `step` (a training step: forward, loss and backward), as
    torch.utils.flop_counter counts them: 2 per multiply-add of the convolutions and matrix
    products. CPU attention kernels (not in its registry; small at these sequence lengths) and
    element-wise work (norms, activations, the optimiser) are not counted, so this is the
    step's least work, not all of it."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        step()
    return counter.get_total_flops() / 1e9


def quickstart_step(name: str, warmup: int, steps: int) -> dict:
    from groundgrasp.training.run import build_module

    cfg = compose(QUICKSTARTS[name])
    gemm = gemm_gflops(int(cfg.threads))
    torch.set_num_threads(int(cfg.threads))
    model = build_module(cfg).model.train()
    channels_last = bool(cfg.get("channels_last", False))
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    batch_size = int(cfg.task.online.batch_size) if cfg.task.name == "rga" else int(cfg.data.batch_size)
    inputs, targets = random_batch(cfg, model, batch_size)
    if channels_last:
        inputs = tuple(x.contiguous(memory_format=torch.channels_last) if torch.is_tensor(x) and x.dim() == 4 else x for x in inputs)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)

    def step():
        loss = model.loss(model(*inputs), targets)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    times = time_steps(step, warmup, steps)
    median, n = statistics.median(times), training_steps(cfg)
    gflop = step_gflop(step)
    row = {"overrides": QUICKSTARTS[name], "task": cfg.task.name, "batch": batch_size, "image_size": int(cfg.backbone.image_size),
           "threads": int(cfg.threads), "channels_last": channels_last, "step_s_median": round(median, 4),
           "step_s": [round(t, 4) for t in times], "training_steps": n, "training_s_estimate": round(n * median, 1),
           "step_gflop": round(gflop, 2), "step_gflops_achieved": round(gflop / median, 1),
           "training_s_at_gemm_rate": round(n * gflop / gemm, 1)}
    if cfg.task.name == "rga":
        row["head"] = affordance_head_costs(model, inputs, warmup, steps)
    return row


def affordance_head_costs(model, inputs, warmup: int, steps: int) -> dict:
    """The rotated head alone (forward and backward on its rotations x batch canvases, rotation
    and un-rotation included), at the model's width and at 16, at its stride and twice it."""
    from torch import nn

    from groundgrasp.models.etrgb import rotate_maps, unrotate_maps

    batch, size, rotations = inputs[0].shape[0], inputs[0].shape[-1], model.num_rotations
    reduced = model.reduce.out_channels  # the head's input: F_a narrowed before rotation
    convs = [m for m in model.head if isinstance(m, nn.Conv2d) and m.kernel_size == (3, 3)]
    groups = next(m.num_groups for m in model.head if isinstance(m, nn.GroupNorm))
    out = {}
    for stride in (model.head_stride, 2 * model.head_stride):
        for width in sorted({convs[0].out_channels, 16}, reverse=True):
            layers, prev = [], reduced
            for conv in convs:
                d = conv.dilation[0]
                layers += [nn.Conv2d(prev, width, 3, padding=d, dilation=d, bias=False), nn.GroupNorm(groups, width), nn.ReLU(inplace=True)]
                prev = width
            head = nn.Sequential(*layers, nn.Conv2d(prev, 1, 1))
            side = size // stride
            x = torch.randn(batch, reduced, side, side, requires_grad=True)

            def step(head=head, x=x, side=side):
                scores = head(rotate_maps(x, rotations, (side, side)))
                unrotate_maps(scores, rotations, (side, side), (size, size)).mean().backward()

            out[f"stride{stride}_width{width}_s"] = round(statistics.median(time_steps(step, warmup, steps)), 4)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quickstarts", default=",".join(QUICKSTARTS))
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    warnings.filterwarnings("ignore")
    report = {"machine": {"cpu": cpu_model(), "cpu_flags": cpu_flags(), "torch": torch.__version__,
                          "fp32_gemm_1024_gflops": {}},
              "command": "python benchmarks/bench_quickstart_step.py " + " ".join(sys.argv[1:]),
              "precision": "fp32", "quickstarts": {}}
    for name in a.quickstarts.split(","):
        if name not in QUICKSTARTS:
            raise SystemExit(f"--quickstarts: unknown {name!r}; choose from {sorted(QUICKSTARTS)}")
        row = quickstart_step(name, a.warmup, a.steps)
        report["machine"]["fp32_gemm_1024_gflops"][str(row["threads"])] = round(gemm_gflops(row["threads"]), 1)
        report["quickstarts"][name] = row
        print(f"{name}: {row['step_s_median']:.3f} s per step (batch {row['batch']}, {row['image_size']} px) x "
              f"{row['training_steps']} steps = about {row['training_s_estimate'] / 60:.0f} min of training; "
              f"{row['step_gflop']:.1f} GFLOP a step at {row['step_gflops_achieved']:.0f} GFLOP/s, so no less than "
              f"{row['training_s_at_gemm_rate'] / 60:.0f} min at this machine's matrix-product rate"
              + (f"; head alone {row['head']}" if "head" in row else ""), flush=True)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
