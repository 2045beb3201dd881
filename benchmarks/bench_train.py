"""Training and inference throughput and peak memory of ETOG, ETRG-A (with / without depth) or
the bare adapted backbone.

Each (implementation, mode) runs in its own process so that peak RSS is its own. With
`--release-dir` the official release (hjy-u/ETOG for etog, hjy-u/ETRG-RGS for etrg; checked out
elsewhere, never in this repository) is timed the same way in the same run, on the same random
RN50 weights.

    python benchmarks/bench_train.py --modes fp32,bf16,bf16_cl --out benchmarks/results/etog_train.json
    python benchmarks/bench_train.py --release-dir /tmp/release --modes fp32,bf16,bf16_cl
    python benchmarks/bench_train.py --target etrg,etrg_nodepth --release-dir /tmp/release_rgs --eval-batch 1
    python benchmarks/bench_train.py --target backbone --backbones r50,r101,vitb16   # issue 2's table
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import subprocess
import sys
import time
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import cpu_flags, cpu_model  # noqa: E402

MODES = {  # name: (autocast bf16, channels_last, torch.compile)
    "fp32": (False, False, False),
    "bf16": (True, False, False),
    "fp32_cl": (False, True, False),
    "bf16_cl": (True, True, False),
    "bf16_cl_compile": (True, True, True),
    "bf16_cl_fast": (True, True, False),  # ours with fast_training=true (cheaper dropout, CLIP stored in bf16)
    # fast_training's kernels in fp32 (cheaper dropout, plain-softmax attention, the projector's tap
    # form; the CLIP stays fp32): the best a CPU without bf16 arithmetic can take (AVX2 only)
    "fp32_fast": (False, False, False),
    "fp32_cl_fast": (False, True, False),
}


CONTEXT = {"etog": 17, "backbone": 17, "etrg": 20, "etrg_nodepth": 20}


def fake_batch(batch: int, size: int, ctx: int = 17) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    tokens = torch.randint(1, 49000, (batch, ctx), generator=g)
    tokens[:, -1] = 49407
    mask = (torch.rand(batch, 1, size, size, generator=g) > 0.7).float()
    maps = torch.rand(batch, 4, size, size, generator=g)
    return {"image": torch.randn(batch, 3, size, size, generator=g), "tokens": tokens, "mask": mask,
            "depth": torch.rand(batch, 1, size, size, generator=g), "grasp_maps": maps}


def build_ours(target: str, backbone: str, size: int):
    import groundgrasp

    task = {"etog": "res", "backbone": "backbone"}.get(target, "rgs")
    extra = {"depth": target == "etrg", "depth_weights": None} if task == "rgs" else {}
    model = groundgrasp.create_model(task, backbone, image_size=size, **extra)

    def step(b):
        out = model(b["image"], b["tokens"], b["depth"])
        if task != "backbone":
            return model.loss(out, b)
        return sum(level.float().mean() for level in out.levels) + out.sentence.float().mean()

    def infer(b):
        return model(b["image"], b["tokens"], b["depth"])

    return model, step, infer


def build_release(target: str, release_dir: str, size: int):
    """The release's ETOG_res (hjy-u/ETOG) or ETRG_depth (hjy-u/ETRG-RGS) on random RN50 weights
    (OpenAI key names, from open_clip's init)."""
    import open_clip
    import torchvision

    sys.path.insert(0, release_dir)
    sys.path.insert(0, str(Path(release_dir).parent / "relpkgs"))
    sd = open_clip.create_model("RN50-quickgelu").state_dict()

    class _Archive:
        def state_dict(self):
            return dict(sd)

        def eval(self):
            return self

    torch.jit.load = lambda *a, **k: _Archive()  # the release reads a TorchScript file; hand it ours
    resnet18 = torchvision.models.resnet18
    torchvision.models.resnet18 = lambda *a, **k: resnet18(weights=None)  # no ImageNet download here (ours: the same)
    from types import SimpleNamespace

    cfg = SimpleNamespace(clip_pretrain="RN50.pt", word_len=CONTEXT[target], ladder_dim=64, nhead=4, multi_stage=3,
                          word_dim=1024, input_size=size, batchnorm=True, lang_fusion_type="multi", bilinear=True,
                          fpn_in=[512, 1024, 1024], fpn_out=[256, 512, 1024], vis_dim=512, num_layers=3, num_head=8,
                          dim_ffn=512, dropout=0.1, intermediate=False)
    if target == "etog":
        from model.segmenter import ETOG_res  # noqa: E402  (the release's module, outside this repo)

        model = ETOG_res(cfg)

        def step(b):
            return model(b["image"], b["tokens"], b["mask"])[2]

        def infer(b):
            return model(b["image"], b["tokens"])

        return model, step, infer
    if target != "etrg":
        raise SystemExit(f"the release has no {target} model")
    from model.segmenter import ETRG_depth  # noqa: E402  (the release's module, outside this repo)

    model = ETRG_depth(cfg)

    def step(b):
        m = b["grasp_maps"]
        return model(b["image"], b["depth"], b["tokens"], b["mask"], m[:, :1], m[:, 1:2], m[:, 2:3], m[:, 3:])[2]

    def infer(b):  # its eval forward needs the target maps too (it compares shapes); returns the maps
        m = b["grasp_maps"]
        return model(b["image"], b["depth"], b["tokens"], b["mask"], m[:, :1], m[:, 1:2], m[:, 2:3], m[:, 3:])

    return model, step, infer


def worker(args) -> dict:
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore")
    bf16, cl, compile_ = MODES[args.mode]
    torch.manual_seed(0)
    if args.impl == "release":
        model, step, infer = build_release(args.target, args.release_dir, args.size)
    else:
        model, step, infer = build_ours(args.target, args.backbone, args.size)
    batch = fake_batch(args.batch, args.size, CONTEXT[args.target])
    eval_batch = fake_batch(args.eval_batch or args.batch, args.size, CONTEXT[args.target])
    if args.mode.endswith("_fast"):
        if args.impl == "release":
            raise SystemExit(f"mode {args.mode} is groundgrasp's fast_training=true; the release has none")
        from groundgrasp.modules.fast_training import freeze_in_bf16, use_fast_training_kernels

        use_fast_training_kernels(model)  # as GroundingTask(fast_training=True) does
        if bf16:
            freeze_in_bf16(model)
    if cl:
        model = model.to(memory_format=torch.channels_last)
        for b in (batch, eval_batch):
            b["image"] = b["image"].contiguous(memory_format=torch.channels_last)
    if compile_:
        step = torch.compile(step)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-5)
    times = []
    model.train()
    for i in range(args.warmup + args.steps):
        t0 = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss = step(batch)
        opt.zero_grad(set_to_none=True)
        loss.float().backward()
        opt.step()
        if i >= args.warmup:
            times.append(time.perf_counter() - t0)
    train_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    model.eval()
    eval_times, eval_error = [], None
    try:
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            for i in range(args.warmup + args.steps):
                t0 = time.perf_counter()
                infer(eval_batch)
                if i >= args.warmup:
                    eval_times.append(time.perf_counter() - t0)
    except Exception as e:  # the release's eval forward cannot run under bf16 (it calls .numpy() on a bf16 map)
        eval_error = f"{type(e).__name__}: {e}"
    train_med = statistics.median(times)
    eval_med = statistics.median(eval_times) if eval_times else float("nan")
    eval_n = args.eval_batch or args.batch
    return {
        "impl": args.impl, "mode": args.mode, "target": args.target, "backbone": args.backbone, "eval_batch": eval_n,
        "train_step_s": times, "train_step_median_s": train_med, "train_samples_per_s": args.batch / train_med,
        "eval_step_s": eval_times, "eval_step_median_s": eval_med, "eval_samples_per_s": eval_n / eval_med,
        "peak_rss_mb": train_rss, "final_loss": float(loss), "eval_error": eval_error,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--target", default="etog", help="comma-separated: etog, etrg, etrg_nodepth, backbone")
    ap.add_argument("--backbones", default="r50")
    ap.add_argument("--modes", default="fp32,bf16,bf16_cl")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--size", type=int, default=416)
    ap.add_argument("--eval-batch", type=int, default=None, help="inference batch (default: --batch)")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--release-dir", default=None, help="a checkout of hjy-u/ETOG (etog) or hjy-u/ETRG-RGS (etrg) outside this repository")
    ap.add_argument("--out", default="benchmarks/results/etog_train.json")
    ap.add_argument("--worker", nargs=4, metavar=("IMPL", "MODE", "BACKBONE", "TARGET"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        args.impl, args.mode, args.backbone, args.target = args.worker
        print("RESULT " + json.dumps(worker(args)))
        return
    targets = args.target.split(",")
    modes = args.modes.split(",")
    runs = [("ours", m, b, t) for t in targets for b in args.backbones.split(",") for m in modes]
    if args.release_dir:
        runs = [("release", m, "r50", t) for t in targets if t in ("etog", "etrg") for m in modes
                if not m.endswith(("compile", "_fast"))] + runs
    results = []
    for impl, mode, bb, target in runs:
        cmd = [sys.executable, __file__, "--worker", impl, mode, bb, target, "--batch", str(args.batch),
               "--size", str(args.size), "--steps", str(args.steps), "--warmup", str(args.warmup), "--threads", str(args.threads)]
        if args.eval_batch:
            cmd += ["--eval-batch", str(args.eval_batch)]
        if args.release_dir:
            cmd += ["--release-dir", args.release_dir]
        r = subprocess.run(cmd, capture_output=True, text=True)
        line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
        if r.returncode or not line:
            print(f"{impl} {mode} {bb} {target} failed:\n{r.stderr[-2000:]}", file=sys.stderr)
            continue
        res = json.loads(line[0][7:])
        results.append(res)
        print(f"{impl:8s} {target:12s} {bb:7s} {mode:16s} train {res['train_step_median_s']:.2f} s/step ({res['train_samples_per_s']:.2f} samples/s)  "
              f"eval {res['eval_samples_per_s']:.2f} samples/s  peak {res['peak_rss_mb']:.0f} MB", flush=True)
    ratios = {}
    for target in targets:  # ours (with or without depth) against the release's fp32 run of that model
        release = [r for r in results if r["impl"] == "release" and r["target"] == ("etrg" if target.startswith("etrg") else target)]
        base = next((r for r in release if r["mode"] == "fp32"), None)
        if not base:
            continue
        best = max(release, key=lambda r: r["train_samples_per_s"])  # the release's fastest training mode
        for r in results:
            if r["impl"] == "ours" and r["target"] == target:
                key = f"{target}/{r['mode']}"
                ratios[key] = {"train_speedup_vs_release_fp32": r["train_samples_per_s"] / base["train_samples_per_s"],
                               "eval_speedup_vs_release_fp32": r["eval_samples_per_s"] / base["eval_samples_per_s"],
                               "peak_memory_ratio_vs_release_fp32": r["peak_rss_mb"] / base["peak_rss_mb"],
                               "release_best_train_mode": best["mode"],
                               "train_speedup_vs_release_best": r["train_samples_per_s"] / best["train_samples_per_s"],
                               "peak_memory_ratio_vs_release_best": r["peak_rss_mb"] / best["peak_rss_mb"]}
                print(f"ours {key}: {ratios[key]['train_speedup_vs_release_fp32']:.2f}x release fp32 training samples/s, "
                      f"{ratios[key]['peak_memory_ratio_vs_release_fp32']:.2f}x its peak memory; "
                      f"{ratios[key]['train_speedup_vs_release_best']:.2f}x / {ratios[key]['peak_memory_ratio_vs_release_best']:.2f}x "
                      f"against its fastest mode ({best['mode']})")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": {"cpu": cpu_model(), "cpu_flags": cpu_flags(), "cpu_threads": args.threads,
                                           "platform": platform.platform(), "torch": torch.__version__},
                               "batch": args.batch, "eval_batch": args.eval_batch or args.batch, "size": args.size,
                               "results": results, "ratios": ratios}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
