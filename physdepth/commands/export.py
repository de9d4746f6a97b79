"""`physdepth export`: a trained model to one ONNX file, checked against PyTorch."""
from __future__ import annotations

import argparse

from ..errors import UserError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="run directory, .safetensors or .ckpt")
    p.add_argument("--out", required=True, help="the .onnx file to write")
    p.add_argument("--height", type=int, help="input height (default: the training size)")
    p.add_argument("--width", type=int, help="input width (default: the training size)")
    p.add_argument("--static", action="store_true",
                   help="fixed batch 1 and size (default: dynamic batch, height and width)")
    p.add_argument("--opset", type=int, default=18, help="ONNX opset version (default 18)")
    p.add_argument("--no-optimize", action="store_true",
                   help="skip the exporter's graph optimiser (export ~2x faster, "
                        "ONNX Runtime ~20%% slower)")


def run(args: argparse.Namespace) -> int:
    from ..export import export_onnx
    from ..io import check_output_file
    check_output_file(args.out, "--out")  # before loading and tracing the model
    for flag in ("height", "width"):
        value = getattr(args, flag)
        if value is not None and value < 1:
            raise UserError(f"--{flag} {value}: must be a positive number of pixels")
    if args.opset < 18:
        raise UserError(f"--opset {args.opset}: the exporter needs opset 18 or later")
    report = export_onnx(args.checkpoint, args.out, args.height, args.width,
                         dynamic=not args.static, opset=args.opset,
                         optimize=not args.no_optimize)
    print(report)
    print(f"use it like a checkpoint: physdepth predict --checkpoint {report.path} IMAGE --out DIR")
    return 0
