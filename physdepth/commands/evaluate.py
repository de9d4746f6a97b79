"""`physdepth evaluate`: Eigen metrics of a model on a dataset, the protocol beside the table."""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from ..errors import UserError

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


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", help="run directory, .safetensors, .ckpt or .onnx")
    p.add_argument("--model", metavar="MODULE:CALLABLE",
                   help="instead of a checkpoint: a Python callable images -> depth (as in "
                        "`physdepth study`; this IMPORTS AND RUNS the named code: name only code "
                        "you trust), or `dcp`, the training-free dark-channel-prior depth")
    add_protocol_arguments(p)
    p.add_argument("--json", default=None, help="also write the result (protocol included) to FILE")
    p.add_argument("--batch-size", type=int, default=4, help="images per forward pass (default 4)")


def dataset_defaults(spec: str) -> dict[str, Any]:
    """The field's protocol for this dataset (caps, crop) from the data registry, if it has one."""
    from ..data import registry
    fn = getattr(registry, "default_protocol", None)
    return dict(fn(spec)) if fn is not None else {"dataset": spec}


def build_protocol(args: argparse.Namespace, dataset: Any = None):
    """Protocol = dataset defaults (registry), overridden by the command-line options."""
    from ..eval.evaluate import Protocol
    defaults = dataset_defaults(args.data)
    fields = {k: defaults[k] for k in ("min_depth", "max_depth", "median_scaling", "crop")
              if k in defaults}
    if args.min_depth is not None:
        fields["min_depth"] = args.min_depth
    if args.max_depth is not None:
        fields["max_depth"] = args.max_depth
    if args.crop is not None:
        fields["crop"] = None if args.crop == "none" else args.crop
    if args.no_median_scaling:
        fields["median_scaling"] = False
    gt_source = getattr(dataset, "gt_source", None) or Protocol.gt_source
    return Protocol(**fields, split=args.split, gt_source=str(gt_source), dataset=args.data)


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

    from ..data.registry import build_dataset
    dataset = build_dataset(args.data, args.split, size[0], size[1], with_sources=False)
    if args.max_images is not None:
        if args.max_images < 1:
            raise UserError(f"--max-images must be >= 1, got {args.max_images}")
        dataset = Subset(dataset, range(min(args.max_images, len(dataset))))
    return dataset


def run(args: argparse.Namespace) -> int:
    from ..eval.evaluate import evaluate, format_table
    from ..inference import load
    from ..io import write_json_atomic

    if args.json:   # before the (long) evaluation: a path that can never be written is refused now
        from ..io import check_output_file
        check_output_file(args.json, "--json")
    if args.batch_size < 1:
        raise UserError(f"--batch-size must be >= 1, got {args.batch_size}")
    if bool(args.checkpoint) == bool(args.model):
        raise UserError("give exactly one of --checkpoint and --model")
    dataset = None
    if args.height and args.width:  # size known: refuse bad data before the (slow) model load
        dataset = open_dataset(args, input_size(args, []))
    if args.model:
        from .study import import_callable
        predictor = import_callable(args.model)
    else:
        predictor = load(args.checkpoint)
    if dataset is None:
        dataset = open_dataset(args, input_size(args, [predictor]))
    protocol = build_protocol(args, getattr(dataset, "dataset", dataset))
    if getattr(predictor, "metric", True) is False and not protocol.median_scaling:
        raise UserError(f"{getattr(predictor, 'name', args.model)} gives relative depth: "
                        "score it with median scaling (drop --no-median-scaling)")
    result = evaluate(predictor, dataset, protocol, batch_size=args.batch_size,
                      progress=not args.no_progress)
    print(format_table(result))
    payload = result.to_dict()
    if getattr(predictor, "has_physics", False):
        # d_R, the depth that the red channel's attenuation alone gives: how much depth the
        # physics carries, scored under the same protocol.
        physics = evaluate(predictor.physics_predictor(), dataset, protocol,
                           batch_size=args.batch_size, progress=not args.no_progress)
        print("\nd_R (the PPM's Beer–Lambert depth from f(R), mu, lambda) under the same protocol:")
        print(format_table(physics))
        payload["d_r"] = physics.to_dict()
    if args.json:
        write_json_atomic(args.json, payload)
        print(f"wrote {args.json}")
    return 0
