"""What several subcommands share: the data and protocol options of `evaluate` and `study`, the
dataset they open, and the `--model MODULE:CALLABLE` loader."""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from pathlib import Path
from typing import Any

from physdepth.data import registry
from physdepth.errors import UserError
from physdepth.evaluation.evaluate import Protocol, dataset_protocol

DEFAULT_SIZE = (192, 640)  # only when neither the model nor the options give an input size


def add_protocol_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared with `physdepth study`: data, split and the scoring protocol."""
    p.add_argument("--data", required=True, help="data spec: synth:night, folder:DIR, kitti:DIR, ...")
    p.add_argument("--split", default="test", help="split to evaluate (default test)")
    p.add_argument("--max-depth", type=float, default=None,
                   help="depth cap in metres (default: the dataset's usual cap, 80 m otherwise)")
    p.add_argument("--min-depth", type=float, default=None, help="minimum depth (default 1e-3 m)")
    p.add_argument("--no-median-scaling", action="store_true",
                   help="score metric depth as is (no per-image median alignment)")
    p.add_argument("--crop", choices=("garg", "eigen", "none"), default=None,
                   help="evaluation crop (default: the dataset's usual crop, none otherwise)")
    p.add_argument("--max-images", type=int, default=None, help="use only the first N images")
    p.add_argument("--height", type=int, default=None, help="image height fed to the model "
                   "(default: the model's training size)")
    p.add_argument("--width", type=int, default=None, help="image width fed to the model")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def build_protocol(args: argparse.Namespace, dataset: Any = None) -> Protocol:
    """Protocol = the dataset's (evaluation.dataset_protocol), overridden by the command line."""
    gt_source = getattr(dataset, "gt_source", None)
    return dataset_protocol(args.data, args.split, gt_source=str(gt_source) if gt_source else None,
                            min_depth=args.min_depth, max_depth=args.max_depth, crop=args.crop,
                            median_scaling=False if args.no_median_scaling else None)


def input_size(args: argparse.Namespace, predictors: list[Any]) -> tuple[int, int]:
    """Image size for the dataset: --height/--width, else the first model's input size."""
    size = next((tuple(p.input_size) for p in predictors
                 if getattr(p, "input_size", None)), DEFAULT_SIZE)
    h, w = args.height or size[0], args.width or size[1]
    if h < 1 or w < 1:
        raise UserError(f"image size: --height and --width must be positive, got {w}x{h}")
    return int(h), int(w)


def open_dataset(args: argparse.Namespace, size: tuple[int, int]):
    """The dataset of --data/--split at `size`, cut to --max-images."""
    from torch.utils.data import Subset

    dataset = registry.build_dataset(args.data, args.split, size[0], size[1], with_sources=False)
    if args.max_images is not None:
        if args.max_images < 1:
            raise UserError(f"--max-images must be >= 1, got {args.max_images}")
        dataset = Subset(dataset, range(min(args.max_images, len(dataset))))
    return dataset


BUILTIN_MODELS = {"dcp": "physdepth.physics.dark_channel:DarkChannelPrior"}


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
