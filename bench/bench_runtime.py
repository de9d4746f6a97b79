"""CPU runtimes side by side: eager fp32, bf16 autocast, ONNX Runtime fp32 / int8, OpenVINO
fp32 / int8, at one size and batch 1, with each one's depth error against eager fp32.

    python bench/bench_runtime.py                      # tiny, 192x640, 1 thread, 5 rounds
    python bench/bench_runtime.py --preset vit-tiny
    python bench/bench_runtime.py --config-override model.decoder_channels=[16,32,64,96,128]
    python bench/bench_runtime.py --quick              # 64x96, static export, 1 round (a check)

Every candidate is the predictor a user gets (`physdepth.load` of a checkpoint with precision
fp32 / bf16, of the exported fp32 .onnx and of its `--quantize int8` file with runtime
onnxruntime / openvino), all at one intra-op thread by default (torch, ONNX Runtime and
OpenVINO alike), timed in interleaved rounds (bench/common.py). Weights: the committed
day-pretrained start (runs/pretrain-start, from scripts/restore_pretrained_start.py) when it fits the preset, else random; parity on
random weights says little (their depth is nearly constant: see `reference_spread`).
Writes bench/results/runtime.json (another --preset P: runtime_P.json; --quick:
runtime_quick.json) and prints a markdown table.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from common import RESULTS, interleaved, machine, set_threads, table, write_results

from physdepth.config import Config, apply_overrides, apply_preset
from physdepth.errors import UserError

PRETRAIN = RESULTS.parents[1] / "runs" / "pretrain-start"   # scripts/restore_pretrained_start.py
CPU_FLAGS = ("avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_bf16", "amx_int8")


def cpu_flags() -> dict[str, bool]:
    """Which of the instruction sets that decide int8 / bf16 speed this CPU has."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return {}
    line = next((ln for ln in text.splitlines() if ln.startswith("flags")), "")
    flags = set(line.split(":", 1)[-1].split())
    return {f: f in flags for f in CPU_FLAGS}


def build_config(preset: str, overrides: list[str], height: int, width: int,
                 weights: str) -> tuple[Config, str]:
    """The run config of the benchmarked model and a line saying which weights it has."""
    cfg = apply_preset(Config(), preset)
    apply_overrides(cfg, overrides)
    cfg.data.height, cfg.data.width = height, width
    if weights == "none":
        return cfg, "random"
    folder = PRETRAIN if weights == "auto" else Path(weights)
    record = folder / "pretrain.json"
    if not record.is_file():
        if weights == "auto":
            return cfg, f"random (no {PRETRAIN}: scripts/restore_pretrained_start.py)"
        raise UserError(f"--weights {folder}: no pretrain.json (a `physdepth pretrain` folder)")
    info = json.loads(record.read_text())
    fits = all(info.get(k) == getattr(cfg.model, k) for k in ("encoder", "ppm_encoder", "neck_dim")) \
        and list(info.get("decoder_channels", [])) == list(cfg.model.decoder_channels)
    if not fits:
        if weights == "auto":
            return cfg, f"random (the pretrained start is {info.get('encoder')}, not this model)"
        raise UserError(f"--weights {folder}: made for {info.get('encoder')} / "
                        f"{info.get('decoder_channels')}, not this model")
    files = info.get("files", {})
    cfg.model.encoder_weights = str(folder / files.get("encoder_weights", "encoder.safetensors"))
    cfg.model.ppm_weights = str(folder / files.get("ppm_weights", "ppm.safetensors"))
    cfg.model.decoder_weights = str(folder / files.get("decoder_weights", "decoder.safetensors"))
    return cfg, f"day-pretrained start ({folder})"


def candidates(model: torch.nn.Module, cfg: Config, fp32: Path, int8: Path | None,
               threads: int) -> tuple[dict, dict[str, str]]:
    """{name: predictor} for every runtime that is available, and {name: why} for the others."""
    from physdepth.runtime.onnxruntime import OnnxPredictor
    from physdepth.runtime.pytorch import Predictor
    preds = {"eager fp32": Predictor(model, cfg, name="eager"),
             "bf16 autocast": Predictor(model, cfg, name="bf16", precision="bf16"),
             "ORT fp32": OnnxPredictor(fp32, threads=threads)}
    missing: dict[str, str] = {}
    if int8 is not None:
        preds["ORT int8"] = OnnxPredictor(int8, threads=threads)
    try:
        from physdepth.runtime.openvino import OpenVinoPredictor
        preds["OpenVINO fp32"] = OpenVinoPredictor(fp32, threads=threads)
        if int8 is not None:
            preds["OpenVINO int8"] = OpenVinoPredictor(int8, threads=threads)
    except UserError as exc:         # OpenVINO not installed: say so in the table
        missing["OpenVINO fp32"] = missing["OpenVINO int8"] = str(exc)
    return preds, missing


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--config-override", nargs="*", default=[], metavar="SECTION.KEY=VALUE",
                        help="run-config overrides of the benchmarked model, e.g. model.neck_dim=128")
    parser.add_argument("--weights", default="auto",
                        help="auto (the committed pretrained start when it fits), none, or a "
                             "`physdepth pretrain` folder")
    parser.add_argument("--height", type=int, default=192)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--rounds", type=int, default=5, help="interleaved timed rounds")
    parser.add_argument("--threads", type=int, default=1, help="intra-op threads of every runtime")
    parser.add_argument("--parity-frames", type=int, default=4)
    parser.add_argument("--calibration-frames", type=int, default=8)
    parser.add_argument("--static", action="store_true",
                        help="export a fixed-size batch-1 graph (default: dynamic, as "
                             "`physdepth export` writes)")
    parser.add_argument("--quick", action="store_true",
                        help="a check that it runs: 64x96, static export, 1 round, 2 frames")
    args = parser.parse_args()
    if args.quick:
        args.height, args.width, args.rounds, args.static = 64, 96, 1, True
        args.parity_frames, args.calibration_frames = 2, 2
    threads = set_threads(args.threads)
    from physdepth.models.build import build_model
    from physdepth.export.onnx import DepthOnly, export_onnx
    from physdepth.export.quantize import PARITY_CONDITIONS, DepthError, quantize_onnx, synthetic_frames

    start = time.perf_counter()
    cfg, weights = build_config(args.preset, args.config_override, args.height, args.width,
                                args.weights)
    model = build_model(cfg).eval()
    flags = cpu_flags()
    print(f"machine: {machine()}  (threads {threads}, {args.rounds} interleaved rounds, medians)")
    print(f"model {args.preset} {' '.join(args.config_override)} at {args.height}x{args.width}, "
          f"batch 1; weights: {weights}")
    print("cpu flags: " + ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in flags.items()))
    notes: dict[str, object] = {"weights": weights, "cpu_flags": flags}
    with tempfile.TemporaryDirectory() as tmp:
        fp32 = Path(tmp) / "model.onnx"
        t = time.perf_counter()
        report = export_onnx(model, fp32, args.height, args.width, dynamic=not args.static, cfg=cfg)
        notes.update(export_s=time.perf_counter() - t, onnx_fp32_mb=report.size_bytes / 1e6,
                     dynamic=report.dynamic)
        int8: Path | None = Path(tmp) / "model-int8.onnx"
        t = time.perf_counter()
        try:
            q = quantize_onnx(fp32, int8, DepthOnly(model), "the fp32 PyTorch model",
                              calibration_frames=args.calibration_frames)
            notes.update(quantize_s=time.perf_counter() - t, onnx_int8_mb=q.size_bytes / 1e6,
                         int8_export_check=q.error.to_dict())
        except UserError as exc:      # over the bound: no int8 rows, the reason in the notes
            notes["int8"] = str(exc)
            int8 = None
        preds, missing = candidates(model, cfg, fp32, int8, threads)
        frames = torch.from_numpy(synthetic_frames(args.height, args.width, args.parity_frames,
                                                   "test", 21, PARITY_CONDITIONS))
        x = frames[:1]
        ref = preds["eager fp32"](frames).numpy()
        errors = {n: DepthError.measure(ref, p(frames).numpy()) for n, p in preds.items()}
        stats = interleaved({n: (lambda p=p: p(x)) for n, p in preds.items()}, args.rounds, warmup=2)
    base = stats["eager fp32"]["median_s"]
    rows = [{"runtime": n, "median_ms": 1e3 * s["median_s"], "min_ms": 1e3 * s["min_s"],
             "vs_eager_fp32": s["median_s"] / base, "median_rel_err": errors[n].median,
             "max_rel_err": errors[n].max, "rounds": s["repeats"]} for n, s in stats.items()]
    rows += [{"runtime": n, "note": why} for n, why in missing.items()]
    title = f"Runtimes, {args.preset}, {args.height}x{args.width}, batch 1, {threads} thread(s)"
    print(table(rows, ["runtime", "median_ms", "min_ms", "vs_eager_fp32", "median_rel_err",
                       "max_rel_err", "rounds", "note"], title))
    spread = errors["eager fp32"].spread
    print(f"\nparity: relative depth error against eager fp32 on {args.parity_frames} held-out "
          f"synthetic frames ({', '.join(PARITY_CONDITIONS[:args.parity_frames])}); a constant "
          f"depth would be off by {100 * spread:.0f} % (reference_spread)")
    if not (flags.get("avx512_bf16") or flags.get("amx_bf16")):
        print("bf16: this CPU has no avx512_bf16 / AMX, so bf16 matrix work has no native "
              "instructions and autocast adds conversions")
    if not (flags.get("avx512_vnni") or flags.get("avx_vnni") or flags.get("amx_int8")):
        print("int8: this CPU has no VNNI / AMX-int8, so int8 convolutions use the slower "
              "u8 x s8 -> int16 path (and the export quantizes weights to 7 bits for it)")
    notes.update(reference_spread=spread, wall_s=time.perf_counter() - start)
    print("notes:", {k: v for k, v in notes.items() if k != "cpu_flags"})
    name = "runtime_quick" if args.quick else ("runtime" if args.preset == "tiny" else f"runtime_{args.preset}")
    payload = {"preset": args.preset, "overrides": args.config_override, "height": args.height,
               "width": args.width, "batch": 1, "threads": threads, "rounds": args.rounds,
               "rows": rows, "notes": notes}
    print(f"wrote {write_results(name, payload)} in {notes['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
