"""`physdepth export`: a trained model to one ONNX file (fp32, or int8 with --quantize), checked
against PyTorch; the file runs with ONNX Runtime or OpenVINO (`predict --runtime`)."""
from __future__ import annotations

import argparse
import contextlib
import threading
from collections.abc import Iterator
from pathlib import Path

from physdepth.errors import UserError
from physdepth.export import onnx as onnx_export
from physdepth.export.quantize import quantize_onnx
from physdepth.files.atomic import check_output_file


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True,
                   help="run directory, .safetensors or .ckpt; with --quantize also an fp32 .onnx "
                        "export (quantized without re-exporting, checked against that file)")
    p.add_argument("--out", required=True, help="the .onnx file to write")
    p.add_argument("--height", type=int, help="input height (default: the training size)")
    p.add_argument("--width", type=int, help="input width (default: the training size)")
    p.add_argument("--static", action="store_true",
                   help="fixed batch 1 and size (default: dynamic batch, height and width)")
    p.add_argument("--opset", type=int, default=18, help="ONNX opset version (default 18)")
    p.add_argument("--no-optimize", action="store_true",
                   help="skip the exporter's graph optimiser (export ~2x faster, "
                        "ONNX Runtime ~20%% slower)")
    p.add_argument("--quantize", choices=["int8"],
                   help="write an int8 file: ONNX Runtime static QDQ quantization (per-channel "
                        "weights, encoders int8, decoder fp32) calibrated on synthetic day / night "
                        "/ fog / rain frames at the export size; refused when its median relative "
                        "depth error against fp32 exceeds 2 %%. Loads like any export. The gain over "
                        "fp32 depends on the CPU's int8 instructions (VNNI / AMX); measure it with "
                        "bench/bench_runtime.py")
    p.add_argument("--calibration-frames", type=int, default=8,
                   help="synthetic frames that calibrate --quantize int8 (default 8)")
    p.add_argument("--no-progress", action="store_true", help="no progress line")


@contextlib.contextmanager
def elapsed_bar(desc: str, enabled: bool = True) -> Iterator[None]:
    """A tqdm line ticking the elapsed time once a second while a step without steps of its own
    runs (tracing, the ONNX exporter, the parity check, int8 calibration: a minute or more on
    a CPU), so that a long export is visibly alive."""
    from tqdm.auto import tqdm
    bar = tqdm(total=None, desc=desc, bar_format="{desc}: {elapsed}", disable=not enabled)
    stop = threading.Event()

    def tick() -> None:
        while not stop.wait(1.0):
            bar.refresh()
    ticker = threading.Thread(target=tick, name="export-progress", daemon=True)
    ticker.start()
    done = False
    try:
        yield
        done = True
    finally:
        stop.set()
        ticker.join()
        bar.leave = done        # a refusal's one-line message stands alone on a terminal
        bar.close()


def run(args: argparse.Namespace) -> int:
    check_output_file(args.out, "--out")  # before loading and tracing the model
    for flag in ("height", "width"):
        value = getattr(args, flag)
        if value is not None and value < 1:
            raise UserError(f"--{flag} {value}: must be a positive number of pixels")
    if args.opset < 18:
        raise UserError(f"--opset {args.opset}: the exporter needs opset 18 or later")
    if args.calibration_frames < 1:
        raise UserError(f"--calibration-frames {args.calibration_frames}: must be at least 1")
    source = Path(args.checkpoint)
    if source.suffix == ".onnx":
        if args.quantize is None:
            raise UserError(f"--checkpoint {source}: already an ONNX file; add --quantize int8 to "
                            "quantize it, or give the run directory to export again")
        if not source.is_file():
            raise UserError(f"--checkpoint {source}: ONNX model not found")
        if source.resolve() == Path(args.out).resolve():
            raise UserError(f"--out {args.out}: would overwrite the fp32 file it quantizes")
        ignored = [f"--{f}" for f in ("height", "width") if getattr(args, f) is not None]
        ignored += ["--static"] * args.static + ["--no-optimize"] * args.no_optimize
        if ignored:
            raise UserError(f"{' '.join(ignored)}: an existing .onnx keeps its own size and graph "
                            "(export again from the checkpoint to change them)")
        with elapsed_bar(f"quantizing {source.name} ({args.quantize}: calibration, parity check)",
                         not args.no_progress):
            report = quantize_onnx(source, args.out, mode=args.quantize,
                                   calibration_frames=args.calibration_frames)
    else:
        steps = "trace, ONNX export, parity check" + (f", {args.quantize} calibration" if args.quantize else "")
        with elapsed_bar(f"exporting {source} to {Path(args.out).name} ({steps})", not args.no_progress):
            report = onnx_export.export_onnx(args.checkpoint, args.out, args.height, args.width,
                                 dynamic=not args.static, opset=args.opset,
                                 optimize=not args.no_optimize, quantize=args.quantize,
                                 calibration_frames=args.calibration_frames)
    print(report)
    print(f"use it like a checkpoint: physdepth predict --checkpoint {report.path} IMAGE --out DIR"
          " [--runtime openvino]")
    return 0
