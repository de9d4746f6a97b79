"""`physdepth ablate`: the paper's ablation rows at equal budget and seed, with a report."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from physdepth.data.synth.scenes import parse_scenes
from physdepth.errors import UserError
from physdepth.experiments import ablation
from physdepth.experiments.ablation import RunsFailed, format_report, run_ablation, select
from physdepth.files.atomic import atomic_open, check_output_dir, check_output_file
from physdepth.training.pretrain import pretrained_overrides


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="runs/ablation", help="output folder (resumable)")
    p.add_argument("--rows", default="all", help="all, or tables / conditions / row keys: physics,main,"
                   "channel,base_channel,attenuation,fr,mu_lambda,g,blds,plugin,night,fog,day, "
                   "night:physics:base, ...")
    p.add_argument("--steps", type=int, default=600, help="training steps per row")
    p.add_argument("--height", type=int, default=64)
    p.add_argument("--width", type=int, default=208)
    p.add_argument("--seeds", default="0", help="comma list; repeated only for --repeat tables")
    p.add_argument("--repeat", default="main",
                   help="comma list of tables run for every seed (the others: first seed only)")
    p.add_argument("--jobs", type=int, default=1, help="trainings at a time (threads split between them)")
    p.add_argument("--report", help="also write the markdown tables to this file")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads per training (default: the cores divided by --jobs)")
    p.add_argument("--pretrained", help="a `physdepth pretrain` folder: rows start from its weights "
                   "(rows marked scratch do not)")
    p.add_argument("--val-every", type=int, default=0,
                   help="validate every N steps for the learning curves (default: the trainer's)")
    p.add_argument("--accelerator", default="cpu", choices=("cpu", "gpu"),
                   help="where each training runs (gpu: the --jobs trainings share one card)")
    p.add_argument("--precision", help="Lightning precision of each training, e.g. bf16-mixed")
    p.add_argument("--workers", type=int, default=1, help="data-loader workers per training")
    p.add_argument("--scenes", default="canyon",
                   help="synthetic scene types of the rows' data: canyon, rural+canyon, mix, ...")
    p.add_argument("--record", help="folder where each finished run's result is also written, and "
                   "found again (commit it to resume on another machine)")


def run(args: argparse.Namespace) -> int:
    parse_scenes(args.scenes)                # an unknown scene type: refused before anything is written
    check_output_dir(args.out, "--out")  # before any training
    if args.report:
        check_output_file(args.report, "--report")
    try:
        seeds = tuple(int(s) for s in args.seeds.split(","))
    except ValueError:
        raise UserError(f"--seeds {args.seeds!r}: expected integers like 0,1,2") from None
    if args.steps < 1 or args.jobs < 1:
        raise UserError("--steps and --jobs must be at least 1")
    if args.workers < 0:
        raise UserError(f"--workers {args.workers}: must be 0 or more")
    if args.pretrained:
        pretrained_overrides(args.pretrained)       # refuses a folder that is not one, now
    budget = ablation.Budget(steps=args.steps, height=args.height, width=args.width, seeds=seeds,
                    repeat_tables=tuple(args.repeat.split(",")), pretrained=args.pretrained,
                    val_every=args.val_every, record=args.record, accelerator=args.accelerator,
                    precision=args.precision, workers=args.workers, scenes=args.scenes)
    try:
        results, failed = run_ablation(args.out, select(args.rows), budget, jobs=args.jobs,
                                       threads=args.threads), None
    except RunsFailed as err:          # report what finished, then name what did not
        results, failed = err.results, err
    import json
    constants = json.loads((Path(args.out) / "ablation.json").read_text())["constant"]
    report = format_report(results, budget, constants)
    print(report)
    if args.report:
        with atomic_open(Path(args.report)) as f:
            f.write(report)
    print(f"wrote {Path(args.out) / 'ablation.json'} and {len(results)} finished run(s) under "
          f"{Path(args.out) / 'runs'}/" + (f" and the report {args.report}" if args.report else ""))
    if failed is not None:
        print(f"physdepth ablate: error: {failed}", file=sys.stderr)
        return 1
    return 0
