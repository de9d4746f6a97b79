"""Inference latency: PhysDepth presets vs the same without PPM vs a Monodepth2 ResNet-18, and
execution modes (eager, inference_mode, bf16 autocast, channels_last, torch.compile, ONNX Runtime).

    python bench/bench_inference.py --part latency   # tiny / tiny-noPPM / ResNet-18, 192x640 + 320x1024, B=1, 8
    python bench/bench_inference.py --part presets   # paper presets +/- PPM at 192x640, B=1
    python bench/bench_inference.py --part modes     # execution modes of tiny at 192x640, B=1
    [--threads 1] [--repeats N]

Random weights (latency does not depend on them). Each part writes
bench/results/inference_<part>.json and prints a markdown table.
"""
from __future__ import annotations

import argparse
import contextlib
import tempfile
import time
from pathlib import Path

import torch

from common import inference_models, interleaved, machine, resnet18_host, set_threads, table, verdict, write_results

from physdepth.models import create_model

PAPER_PRESETS = ("vitb32", "vitb16", "convnext-t", "midas")


def forward_fn(model: torch.nn.Module, x: torch.Tensor, autocast: bool = False):
    """A zero-argument call running ``model(x).depth`` under inference_mode (+ bf16 autocast)."""
    def run():
        with torch.inference_mode(), (torch.autocast("cpu", torch.bfloat16) if autocast
                                      else contextlib.nullcontext()):
            return model(x).depth
    return run


def part_latency(repeats: int) -> dict:
    models = inference_models()
    rows = []
    for (h, w) in ((192, 640), (320, 1024)):
        for b in (1, 8):
            x = torch.rand(b, 3, h, w)
            reps = repeats if b * h * w <= 8 * 192 * 640 else max(2, repeats - 1)
            stats = interleaved({n: forward_fn(m, x) for n, m in models.items()}, reps, warmup=1)
            for n, s in stats.items():
                rows.append({"model": n, "size": f"{h}x{w}", "batch": b,
                             "median_ms": 1e3 * s["median_s"], "min_ms": 1e3 * s["min_s"],
                             "ms_per_image": 1e3 * s["median_s"] / b, "repeats": s["repeats"]})
    targets = []
    for size in ("192x640", "320x1024"):
        for b in (1, 8):
            get = {r["model"]: r["median_ms"] for r in rows if r["size"] == size and r["batch"] == b}
            ppm = get["tiny"] / get["tiny (no PPM)"] - 1
            targets.append({"size": size, "batch": b, "target": "PPM overhead <= 25 %",
                            "value": f"{100 * ppm:.1f} %", "verdict": verdict(ppm, 0.25)})
            if "ResNet-18 (Monodepth2)" in get:
                ratio = get["tiny"] / get["ResNet-18 (Monodepth2)"]
                targets.append({"size": size, "batch": b, "target": "tiny <= 0.5x ResNet-18",
                                "value": f"{ratio:.2f}x",
                                "verdict": verdict(ratio, 0.5) if size == "192x640" else "(info)"})
    print(table(rows, ["model", "size", "batch", "median_ms", "min_ms", "ms_per_image", "repeats"],
                "Inference latency"))
    print()
    print(table(targets, ["size", "batch", "target", "value", "verdict"], "Targets"))
    return {"rows": rows, "targets": targets,
            "params_M": {n: sum(p.numel() for p in m.parameters()) / 1e6 for n, m in models.items()}}


def part_presets(repeats: int) -> dict:
    x = torch.rand(1, 3, 192, 640)
    rows = []
    host = resnet18_host()
    for preset in PAPER_PRESETS:
        models = {preset: create_model(preset).eval(),
                  f"{preset} (no PPM)": create_model(preset, use_ppm=False).eval()}
        if host is not None:   # the same baseline in every round: ratios within one pairing
            models["ResNet-18 (Monodepth2)"] = host.eval()
        stats = interleaved({n: forward_fn(m, x) for n, m in models.items()}, repeats, warmup=1)
        base = stats[f"{preset} (no PPM)"]["median_s"]
        for n, s in stats.items():
            row = {"preset": preset, "model": n, "median_ms": 1e3 * s["median_s"],
                   "vs_no_ppm": s["median_s"] / base, "repeats": s["repeats"],
                   "params_M": sum(p.numel() for p in models[n].parameters()) / 1e6}
            if host is not None:
                row["vs_resnet18"] = s["median_s"] / stats["ResNet-18 (Monodepth2)"]["median_s"]
            rows.append(row)
        del models
    print(table(rows, ["preset", "model", "params_M", "median_ms", "vs_no_ppm", "vs_resnet18",
                       "repeats"], "Paper presets, 192x640, batch 1"))
    return {"rows": rows}


def part_modes(repeats: int, compile_budget_s: float = 60.0) -> dict:
    from physdepth.export.onnx import export_onnx
    from physdepth.runtime.onnxruntime import OnnxPredictor
    model = create_model("tiny").eval()
    x = torch.rand(1, 3, 192, 640)

    def eager_no_grad():
        with torch.no_grad():
            return model(x).depth
    candidates = {"eager (no_grad)": eager_no_grad}
    candidates["inference_mode"] = forward_fn(model, x)
    candidates["bf16 autocast"] = forward_fn(model, x, autocast=True)
    cl_model = create_model("tiny").eval().to(memory_format=torch.channels_last)
    cl_model.load_state_dict(model.state_dict())
    x_cl = x.contiguous(memory_format=torch.channels_last)
    candidates["channels_last"] = forward_fn(cl_model, x_cl)
    notes = {}

    # torch.compile: kept only if the cold compile fits the budget.
    compiled = torch.compile(model)
    start = time.perf_counter()
    try:
        forward_fn(compiled, x)()
        compile_s = time.perf_counter() - start
        notes["compile_s"] = compile_s
        if compile_s <= compile_budget_s:
            candidates["torch.compile"] = forward_fn(compiled, x)
        else:
            notes["compile"] = f"skipped: cold compile took {compile_s:.0f} s > {compile_budget_s:.0f} s"
    except Exception as exc:  # noqa: BLE001 (report, do not crash the bench)
        notes["compile"] = f"failed: {type(exc).__name__}: {str(exc).splitlines()[0][:120]}"

    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        report = export_onnx(model, Path(tmp) / "tiny.onnx", 192, 640)
        notes["onnx_export_s"] = time.perf_counter() - start
        notes["onnx_parity_max_rel"] = report.max_rel_error
        notes["onnx_parity_max_abs_m"] = report.max_abs_error
        runner = OnnxPredictor(report.path, threads=torch.get_num_threads()).runner
        candidates["ONNX Runtime"] = lambda: runner(x)
        stats = interleaved(candidates, repeats, warmup=2)
    base = stats["eager (no_grad)"]["median_s"]
    rows = [{"mode": n, "median_ms": 1e3 * s["median_s"], "min_ms": 1e3 * s["min_s"],
             "vs_eager": s["median_s"] / base, "repeats": s["repeats"]} for n, s in stats.items()]
    ort = stats["ONNX Runtime"]["median_s"] / base
    targets = [{"target": "ONNX Runtime <= 0.8x eager", "value": f"{ort:.2f}x",
                "verdict": verdict(ort, 0.8)},
               {"target": "ONNX parity <= 1e-3 relative", "value": f"{report.max_rel_error:.2g}",
                "verdict": verdict(report.max_rel_error, 1e-3)}]
    print(table(rows, ["mode", "median_ms", "min_ms", "vs_eager", "repeats"],
                "Execution modes, tiny, 192x640, batch 1"))
    print()
    print(table(targets, ["target", "value", "verdict"], "Targets"))
    print("notes:", notes)
    return {"rows": rows, "targets": targets, "notes": notes}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=("latency", "presets", "modes"), required=True)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, help="timed rounds (default 3 latency, 2 presets, 5 modes)")
    args = parser.parse_args()
    threads = set_threads(args.threads)
    repeats = args.repeats or {"latency": 3, "presets": 2, "modes": 5}[args.part]
    print(f"machine: {machine()}  (torch threads {threads}, {repeats} interleaved rounds, medians)")
    start = time.perf_counter()
    result = {"latency": part_latency, "presets": part_presets, "modes": part_modes}[args.part](repeats)
    result["wall_s"] = time.perf_counter() - start
    print(f"wrote {write_results(f'inference_{args.part}', {'threads': threads, **result})} "
          f"in {result['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
