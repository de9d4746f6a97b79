"""`physdepth evaluate`: Eigen metrics of a model on a dataset, the protocol beside the table."""
from __future__ import annotations

import argparse

from physdepth.cli.options import (add_protocol_arguments, build_protocol, import_callable, input_size,
                                   open_dataset)
from physdepth.errors import UserError
from physdepth.evaluation.evaluate import evaluate, format_table
from physdepth.files.atomic import check_output_file, write_json_atomic
from physdepth.models.zoo import DEFAULT_MODEL
from physdepth.runtime import load as runtime_load



def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", help="run directory, .safetensors, .ckpt, .onnx or a shipped "
                                        f"model's name (default without --model: {DEFAULT_MODEL})")
    p.add_argument("--model", metavar="MODULE:CALLABLE",
                   help="instead of a checkpoint: a Python callable images -> depth (as in "
                        "`physdepth study`; this IMPORTS AND RUNS the named code: name only code "
                        "you trust), or `dcp`, the training-free dark-channel-prior depth")
    add_protocol_arguments(p)
    p.add_argument("--json", default=None, help="also write the result (protocol included) to FILE")
    p.add_argument("--batch-size", type=int, default=4, help="images per forward pass (default 4)")


def run(args: argparse.Namespace) -> int:

    if args.json:   # before the (long) evaluation: a path that can never be written is refused now
        check_output_file(args.json, "--json")
    if args.batch_size < 1:
        raise UserError(f"--batch-size must be >= 1, got {args.batch_size}")
    if args.checkpoint and args.model:
        raise UserError("give one of --checkpoint and --model, not both")
    if not args.model:
        args.checkpoint = args.checkpoint or DEFAULT_MODEL
    dataset = None
    if args.height and args.width:  # size known: refuse bad data before the (slow) model load
        dataset = open_dataset(args, input_size(args, []))
    if args.model:
        predictor = import_callable(args.model)
    else:
        predictor = runtime_load.load(args.checkpoint)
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
