"""Training and evaluation throughput and peak memory of ETOG (or the bare adapted backbone).

Each (implementation, mode) runs in its own process so that peak RSS is its own. With
`--release-dir` the official release (hjy-u/ETOG, checked out elsewhere, never in this
repository) is timed the same way in the same run, on the same random RN50 weights.

    python benchmarks/bench_etog_train.py --modes fp32,bf16,bf16_cl --out benchmarks/results/etog_train.json
    python benchmarks/bench_etog_train.py --release-dir /tmp/release --modes fp32,bf16,bf16_cl
    python benchmarks/bench_etog_train.py --target backbone --backbones r50,r101,vitb16   # issue 2's table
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

MODES = {  # name: (autocast bf16, channels_last, torch.compile)
    "fp32": (False, False, False),
    "bf16": (True, False, False),
    "fp32_cl": (False, True, False),
    "bf16_cl": (True, True, False),
    "bf16_cl_compile": (True, True, True),
}


def fake_batch(batch: int, size: int, ctx: int = 17):
    g = torch.Generator().manual_seed(0)
    tokens = torch.randint(1, 49000, (batch, ctx), generator=g)
    tokens[:, -1] = 49407
    mask = (torch.rand(batch, 1, size, size, generator=g) > 0.7).float()
    return torch.randn(batch, 3, size, size, generator=g), tokens, mask


def build_ours(target: str, backbone: str, size: int):
    import groundgrasp

    model = groundgrasp.create_model("res" if target == "etog" else "backbone", backbone, image_size=size)

    def step(img, tok, mask):
        out = model(img, tok)
        if target == "etog":
            return model.loss(out, mask)
        return sum(level.float().mean() for level in out.levels) + out.sentence.float().mean()

    def infer(img, tok):
        return model(img, tok)

    return model, step, infer


def build_release(release_dir: str, size: int):
    """The release's ETOG_res on random RN50 weights (OpenAI key names, from open_clip's init)."""
    import open_clip

    sys.path.insert(0, release_dir)
    sys.path.insert(0, str(Path(release_dir).parent / "relpkgs"))
    sd = open_clip.create_model("RN50-quickgelu").state_dict()

    class _Archive:
        def state_dict(self):
            return dict(sd)

        def eval(self):
            return self

    torch.jit.load = lambda *a, **k: _Archive()  # the release reads a TorchScript file; hand it ours
    from types import SimpleNamespace

    from model.segmenter import ETOG_res  # noqa: E402  (the release's module, outside this repo)

    cfg = SimpleNamespace(clip_pretrain="RN50.pt", word_len=17, ladder_dim=64, nhead=4, multi_stage=3, word_dim=1024,
                          input_size=size, batchnorm=True, lang_fusion_type="multi", bilinear=True, fpn_in=[512, 1024, 1024],
                          fpn_out=[256, 512, 1024], vis_dim=512, num_layers=3, num_head=8, dim_ffn=512, dropout=0.1,
                          intermediate=False)
    model = ETOG_res(cfg)

    def step(img, tok, mask):
        return model(img, tok, mask)[2]

    def infer(img, tok):
        return model(img, tok)

    return model, step, infer


def worker(args) -> dict:
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore")
    bf16, cl, compile_ = MODES[args.mode]
    torch.manual_seed(0)
    if args.impl == "release":
        model, step, infer = build_release(args.release_dir, args.size)
    else:
        model, step, infer = build_ours(args.target, args.backbone, args.size)
    img, tok, mask = fake_batch(args.batch, args.size)
    if cl:
        model = model.to(memory_format=torch.channels_last)
        img = img.contiguous(memory_format=torch.channels_last)
    if compile_:
        step = torch.compile(step)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-5)
    times = []
    model.train()
    for i in range(args.warmup + args.steps):
        t0 = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss = step(img, tok, mask)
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
                infer(img, tok)
                if i >= args.warmup:
                    eval_times.append(time.perf_counter() - t0)
    except Exception as e:  # the release's eval forward cannot run under bf16 (it calls .numpy() on a bf16 map)
        eval_error = f"{type(e).__name__}: {e}"
    train_med = statistics.median(times)
    eval_med = statistics.median(eval_times) if eval_times else float("nan")
    return {
        "impl": args.impl, "mode": args.mode, "target": args.target, "backbone": args.backbone,
        "train_step_s": times, "train_step_median_s": train_med, "train_samples_per_s": args.batch / train_med,
        "eval_step_s": eval_times, "eval_step_median_s": eval_med, "eval_samples_per_s": args.batch / eval_med,
        "peak_rss_mb": train_rss, "final_loss": float(loss), "eval_error": eval_error,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--target", choices=["etog", "backbone"], default="etog")
    ap.add_argument("--backbones", default="r50")
    ap.add_argument("--modes", default="fp32,bf16,bf16_cl")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--size", type=int, default=416)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--release-dir", default=None, help="a checkout of hjy-u/ETOG outside this repository")
    ap.add_argument("--out", default="benchmarks/results/etog_train.json")
    ap.add_argument("--worker", nargs=3, metavar=("IMPL", "MODE", "BACKBONE"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        args.impl, args.mode, args.backbone = args.worker
        print("RESULT " + json.dumps(worker(args)))
        return
    runs = [("ours", m, b) for b in args.backbones.split(",") for m in args.modes.split(",")]
    if args.release_dir:
        runs = [("release", m, "r50") for m in args.modes.split(",") if not m.endswith("compile")] + runs
    results = []
    for impl, mode, bb in runs:
        cmd = [sys.executable, __file__, "--worker", impl, mode, bb, "--target", args.target, "--batch", str(args.batch),
               "--size", str(args.size), "--steps", str(args.steps), "--warmup", str(args.warmup), "--threads", str(args.threads)]
        if args.release_dir:
            cmd += ["--release-dir", args.release_dir]
        r = subprocess.run(cmd, capture_output=True, text=True)
        line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
        if r.returncode or not line:
            print(f"{impl} {mode} {bb} failed:\n{r.stderr[-2000:]}", file=sys.stderr)
            continue
        res = json.loads(line[0][7:])
        results.append(res)
        print(f"{impl:8s} {bb:7s} {mode:16s} train {res['train_step_median_s']:.2f} s/step ({res['train_samples_per_s']:.2f} samples/s)  "
              f"eval {res['eval_samples_per_s']:.2f} samples/s  peak {res['peak_rss_mb']:.0f} MB", flush=True)
    ratios = {}
    base = next((r for r in results if r["impl"] == "release" and r["mode"] == "fp32"), None)
    if base:
        for r in results:
            if r["impl"] == "ours":
                ratios[r["mode"]] = {"train_speedup_vs_release_fp32": r["train_samples_per_s"] / base["train_samples_per_s"],
                                     "eval_speedup_vs_release_fp32": r["eval_samples_per_s"] / base["eval_samples_per_s"],
                                     "peak_memory_ratio_vs_release_fp32": r["peak_rss_mb"] / base["peak_rss_mb"]}
        for mode, r in ratios.items():
            print(f"ours {mode}: {r['train_speedup_vs_release_fp32']:.2f}x release fp32 training samples/s, "
                  f"{r['peak_memory_ratio_vs_release_fp32']:.2f}x its peak memory")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": {"cpu_threads": args.threads, "platform": platform.platform(), "torch": torch.__version__},
                               "batch": args.batch, "size": args.size, "results": results, "ratios": ratios}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
