"""`physdepth study`: the attenuation-robustness study (Alg. 1) of one or more depth models —
our checkpoints, exported ONNX files, or any Python callable images → depth."""
from __future__ import annotations

import argparse

from pathlib import Path
from typing import Any

from physdepth.cli.options import add_protocol_arguments, build_protocol, import_callable, input_size, open_dataset
from physdepth.errors import UserError
from physdepth.evaluation.study import (DEFAULT_BETAS, attenuation_study, format_study,
                                        parse_airlight, parse_betas, plot_study)
from physdepth.files.atomic import (atomic_path, check_output_dir, check_regular_target,
                                    write_json_atomic)
from physdepth.models.zoo import DEFAULT_MODEL
from physdepth.runtime import load as runtime_load


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", action="append", default=[], metavar="CKPT",
                   help="run directory, .safetensors, .ckpt or a shipped model's name (repeatable; "
                        f"default when no model is given: {DEFAULT_MODEL})")
    p.add_argument("--onnx", action="append", default=[], metavar="FILE",
                   help="exported ONNX model (repeatable)")
    p.add_argument("--model", action="append", default=[], metavar="MODULE:CALLABLE",
                   help="a Python callable images (B,3,H,W) in [0,1] -> depth (B,1,H,W) metres, "
                        "from a file (path/to/file.py:fn) or a module (pkg.mod:fn, also looked "
                        "up in the working folder, after installed modules). This IMPORTS AND "
                        "RUNS the named code: name only code you trust. A class is "
                        "instantiated without arguments; `dcp` is the built-in training-free "
                        "dark-channel-prior depth (repeatable)")
    add_protocol_arguments(p)
    p.add_argument("--betas", default=None,
                   help="ascending extinction coefficients, e.g. 0,0.01,0.02 or 0,0.005,...,0.05 "
                        "(default: 11 levels 0..0.05)")
    p.add_argument("--airlight", default="0.1,0.1,0.1",
                   help="airlight A, RGB in [0, 1] (default 0.1,0.1,0.1)")
    p.add_argument("--level-batch", type=int, default=16,
                   help="at most this many attenuation levels per forward pass (memory; default 16)")
    p.add_argument("--out", required=True, help="output folder for study.json and study.png")


# Models that need no file: `--model dcp` is the training-free dark-channel-prior depth.
def _unique(name: str, taken: dict) -> str:
    out, i = name, 2
    while out in taken:
        out, i = f"{name}#{i}", i + 1
    return out


def load_models(args: argparse.Namespace) -> dict[str, Any]:
    """Every --checkpoint, --onnx and --model, by a unique display name."""
    models: dict[str, Any] = {}
    if not (args.checkpoint or args.onnx or args.model):
        args.checkpoint = [DEFAULT_MODEL]
    for path in [*args.checkpoint, *args.onnx]:
        pred = runtime_load.load(path)
        models[_unique(str(getattr(pred, "name", None) or Path(path).stem), models)] = pred
    for spec in args.model:
        fn = import_callable(spec)
        module_part, _, attr = spec.rpartition(":")
        default = f"{Path(module_part).stem if module_part.endswith('.py') else module_part}:{attr}"
        models[_unique(str(getattr(fn, "name", None) or default), models)] = fn
    return models


def run(args: argparse.Namespace) -> int:
    check_output_dir(args.out, "--out")  # before any model loads
    for name in ("study.json", "study.png"):  # os.replace would swap a device / FIFO for a file
        check_regular_target(Path(args.out) / name, "--out")

    betas = parse_betas(args.betas) if args.betas is not None else list(DEFAULT_BETAS)
    airlight = parse_airlight(args.airlight)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a folder")
    models = load_models(args)
    dataset = open_dataset(args, input_size(args, list(models.values())))
    protocol = build_protocol(args, getattr(dataset, "dataset", dataset))
    result = attenuation_study(models, dataset, betas, airlight, protocol,
                               level_batch=args.level_batch, progress=not args.no_progress)
    print(format_study(result))
    # Both files appear together or not at all: the JSON is renamed into place only after the
    # plot has been written.
    with atomic_path(out / "study.json") as tmp_json:
        write_json_atomic(tmp_json, result.to_dict())
        plot_study(result, out / "study.png")
    print(f"wrote {out / 'study.json'} and {out / 'study.png'}")
    return 0
