"""Artifact commands.

    python -m groundgrasp.hub export RUN/checkpoints/best.ckpt artifacts/etog_r50 [--bf16]
    python -m groundgrasp.hub convert-official best_model.pth artifacts/etog_r50_official --task res
    python -m groundgrasp.hub export-onnx artifacts/etrg_r50 etrg_r50.onnx [--weights auto]
    python -m groundgrasp.hub export-aoti artifacts/etrg_r50 etrg_r50.pt2   (compiled ahead of time)
    python -m groundgrasp.hub quantize-onnx etrg_r50.onnx etrg_r50.int8.onnx --calibration frames.jsonl
    python -m groundgrasp.hub info artifacts/etog_r50
    python -m groundgrasp.hub push artifacts/etog_r50 user/etog-r50
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _size(path: Path) -> str:
    return f"{(path / 'adapter_model.safetensors').stat().st_size / 2**20:.1f} MiB"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m groundgrasp.hub", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    ex = sub.add_parser("export", help="a groundgrasp Lightning checkpoint -> an artifact folder")
    ex.add_argument("checkpoint")
    ex.add_argument("out")
    ex.add_argument("--bf16", action="store_true", help="store bfloat16 tensors (half the size)")
    ex.add_argument("--metrics", help="a JSON file of metrics to record (default: the run's test_metrics.json)")
    co = sub.add_parser("convert-official", help="an official hjy-u/ETOG or hjy-u/ETRG-RGS .pth -> an artifact folder")
    co.add_argument("checkpoint")
    co.add_argument("out")
    co.add_argument("--task", choices=["res", "rgs"], default=None, help="default: detected from the keys")
    co.add_argument("--backbone", default=None, help="r50, r101 or vitb16 (default: detected from the shapes)")
    co.add_argument("--bf16", action="store_true")
    co.add_argument("--metrics", help="a JSON file of metrics to record (e.g. the paper's numbers, marked as such)")
    ox = sub.add_parser("export-onnx", help="an artifact or checkpoint (on its frozen CLIP) -> one ONNX file")
    ox.add_argument("model", help="an artifact folder, a hub id or a groundgrasp .ckpt")
    ox.add_argument("out", help="the .onnx file to write")
    ox.add_argument("--weights", default="auto", help="the CLIP weights (default: those the model was trained on)")
    ao = sub.add_parser("export-aoti", help="an artifact or checkpoint -> an AOTInductor .pt2 package (no compile at load)")
    ao.add_argument("model", help="an artifact folder, a hub id or a groundgrasp .ckpt")
    ao.add_argument("out", help="the .pt2 file to write")
    ao.add_argument("--weights", default="auto", help="the CLIP weights (default: those the model was trained on)")
    qo = sub.add_parser("quantize-onnx", help="an exported fp32 .onnx -> an int8 one, calibrated on your frames")
    qo.add_argument("model", help="a .onnx file written by export-onnx")
    qo.add_argument("out", help="the int8 .onnx file to write")
    qo.add_argument("--calibration", required=True,
                    help='a JSON-lines file, one frame per line: {"image": ..., "text": ..., "depth": ...} '
                         "(paths relative to the file); frames like those the model will see")
    qo.add_argument("--frames", type=int, default=32, help="use at most this many of them (default 32)")
    # the choices of onnx_export.SCOPE_CHOICES / CALIBRATION_METHODS, written out so that parsing the
    # command line does not import torch (a test keeps them equal)
    qo.add_argument("--scope", choices=["encoders", "visual", "depth", "all"], default="encoders",
                    help="whose Conv/MatMul/Gemm go int8: the image encoders (default; the CLIP image tower and the "
                         "depth branch), the CLIP image tower or the depth branch alone, or every one of them")
    qo.add_argument("--calibration-method", choices=["minmax", "percentile", "entropy"], default="minmax",
                    help="how activation ranges are set from the frames (ONNX Runtime's calibration methods)")
    info = sub.add_parser("info", help="print an artifact's config")
    info.add_argument("artifact")
    push = sub.add_parser("push", help="upload an artifact folder to the Hugging Face hub")
    push.add_argument("artifact")
    push.add_argument("repo_id")
    push.add_argument("--private", action="store_true")
    args = ap.parse_args(argv)

    from .artifact import ArtifactError, export_checkpoint, push_to_hub, read_artifact_info

    try:
        metrics = json.loads(Path(args.metrics).read_text()) if getattr(args, "metrics", None) else None
        if args.command == "export":
            out = export_checkpoint(args.checkpoint, args.out, dtype="bfloat16" if args.bf16 else "float32", metrics=metrics)
            print(f"wrote {out} ({_size(out)})")
        elif args.command == "convert-official":
            from .official import convert_official_checkpoint

            out = convert_official_checkpoint(args.checkpoint, args.out, task=args.task, backbone=args.backbone,
                                              dtype="bfloat16" if args.bf16 else "float32", metrics=metrics)
            print(f"wrote {out} ({_size(out)}; the frozen CLIP was dropped)")
        elif args.command == "export-onnx":
            from ..onnx_export import export_onnx
            from .loading import load_model

            out = export_onnx(load_model(args.model, weights=None if args.weights == "null" else args.weights), args.out)
            print(f"wrote {out} ({out.stat().st_size / 2**20:.1f} MiB, the frozen CLIP included)")
        elif args.command == "export-aoti":
            from ..onnx_export import export_aoti
            from .loading import load_model

            out = export_aoti(load_model(args.model, weights=None if args.weights == "null" else args.weights), args.out)
            print(f"wrote {out} ({out.stat().st_size / 2**20:.1f} MiB, compiled for this CPU, the frozen CLIP included)")
        elif args.command == "quantize-onnx":
            from ..onnx_export import (
                SCOPE_CHOICES,
                calibration_feeds,
                load_onnx,
                quantize_onnx,
                read_calibration_list,
            )

            frames = read_calibration_list(args.calibration)[: args.frames]
            feeds = calibration_feeds(load_onnx(args.model), frames, base=Path(args.calibration).expanduser().parent)
            out = quantize_onnx(args.model, args.out, feeds, scopes=SCOPE_CHOICES[args.scope],
                               calibration=args.calibration_method)
            print(f"wrote {out} ({out.stat().st_size / 2**20:.1f} MiB, int8, calibrated on {len(feeds)} frames)")
        elif args.command == "info":
            print(json.dumps(read_artifact_info(args.artifact).raw, indent=2))
        elif args.command == "push":
            print(push_to_hub(args.artifact, args.repo_id, private=args.private))
    except (ArtifactError, OSError, ValueError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
