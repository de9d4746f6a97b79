"""`physdepth study`: the attenuation-robustness study (Alg. 1) of one or more depth models —
our checkpoints, exported ONNX files, or any Python callable images → depth."""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from pathlib import Path
from typing import Any

from ..errors import UserError
from .evaluate import add_protocol_arguments, build_protocol, input_size, open_dataset


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", action="append", default=[], metavar="CKPT",
                   help="run directory, .safetensors or .ckpt (repeatable)")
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
BUILTIN_MODELS = {"dcp": "physdepth.physics:DarkChannelPrior"}


def import_callable(spec: str) -> Any:
    """`path/to/file.py:name`, `package.module:name` or a built-in name (BUILTIN_MODELS) → the
    callable (a class is instantiated)."""
    builtin = spec in BUILTIN_MODELS
    spec = BUILTIN_MODELS.get(spec, spec)
    module_part, sep, attr = spec.rpartition(":")
    if not sep or not module_part or not attr:
        raise UserError(f"--model {spec!r}: expected MODULE:CALLABLE (e.g. mymodels.py:predict)")
    module = _import_module(module_part, spec, user=not builtin)
    obj: Any = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise UserError(f"--model {spec!r}: {module_part} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if isinstance(obj, type):
        try:
            obj = obj()
        except Exception as exc:
            raise UserError(f"--model {spec!r}: cannot construct {attr}() ({exc})") from exc
    if not callable(obj):
        raise UserError(f"--model {spec!r}: {attr} is a {type(obj).__name__}, not callable")
    return obj


def _import_module(module_part: str, spec: str, user: bool = True) -> Any:
    """Import `module_part` (a .py file or a dotted module name) and return the module.

    A built-in name (``user=False``) is imported as is: sys.path is left alone, so a file in the
    working folder named like a library (matplotlib.py, torch.py) is never run. Only for a
    user's dotted module is the working folder put on sys.path — at the end, so installed
    packages still win over a same-named file there."""
    path = Path(module_part)
    try:
        if not user:
            return importlib.import_module(module_part)
        if path.suffix == ".py" or path.is_file():
            if not path.is_file():
                raise UserError(f"--model {spec!r}: file {path} not found")
            name = f"physdepth_user_{abs(hash(str(path.resolve())))}"
            mod_spec = importlib.util.spec_from_file_location(name, path)
            if mod_spec is None or mod_spec.loader is None:
                raise UserError(f"--model {spec!r}: {path} is not an importable Python file")
            module = importlib.util.module_from_spec(mod_spec)
            sys.modules[name] = module
            mod_spec.loader.exec_module(module)
            return module
        cwd = str(Path.cwd())
        if "" not in sys.path and cwd not in sys.path:
            sys.path.append(cwd)  # user modules in the working folder, after installed ones
        return importlib.import_module(module_part)
    except UserError:
        raise
    except Exception as exc:  # the user's module failed: say which and why, on one line
        raise UserError(f"--model {spec!r}: cannot import {module_part} "
                        f"({type(exc).__name__}: {exc})") from exc


def _unique(name: str, taken: dict) -> str:
    out, i = name, 2
    while out in taken:
        out, i = f"{name}#{i}", i + 1
    return out


def load_models(args: argparse.Namespace) -> dict[str, Any]:
    """Every --checkpoint, --onnx and --model, by a unique display name."""
    from ..inference import load
    models: dict[str, Any] = {}
    for path in [*args.checkpoint, *args.onnx]:
        pred = load(path)
        models[_unique(str(getattr(pred, "name", None) or Path(path).stem), models)] = pred
    for spec in args.model:
        fn = import_callable(spec)
        module_part, _, attr = spec.rpartition(":")
        default = f"{Path(module_part).stem if module_part.endswith('.py') else module_part}:{attr}"
        models[_unique(str(getattr(fn, "name", None) or default), models)] = fn
    if not models:
        raise UserError("study: give at least one --checkpoint, --onnx or --model")
    return models


def run(args: argparse.Namespace) -> int:
    from ..io import atomic_path, check_output_dir, write_json_atomic
    from ..study import (DEFAULT_BETAS, attenuation_study, format_study, parse_airlight,
                         parse_betas, plot_study)
    from ..io import check_regular_target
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
