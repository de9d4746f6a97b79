"""`physdepth synth`: write the built-in synthetic world to disk in the generic folder format."""
from __future__ import annotations

import argparse

from physdepth.data.synth.dataset import CONDITION_NAMES, SCENE_TYPES, write_synthetic
from physdepth.files.atomic import check_output_dir


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `physdepth synth`."""
    parser.add_argument("--out", required=True, help="output folder (created if missing)")
    parser.add_argument("--condition", default="night",
                        help=f"lighting / weather: {', '.join(CONDITION_NAMES)} (default night)")
    parser.add_argument("--scenes", default="canyon",
                        help=f"scene types joined with '+' ({', '.join(SCENE_TYPES)}) or mix; clip s is of "
                             "type s modulo their number (default canyon)")
    parser.add_argument("--camera", default="vary", choices=("vary", "fixed"),
                        help="vary: a camera drawn per clip of the open types (default); fixed: the canyon's")
    parser.add_argument("--sequences", type=int, default=4, help="number of clips (default 4)")
    parser.add_argument("--frames", type=int, default=10, help="frames per clip, at least 3 (default 10)")
    parser.add_argument("--width", type=int, default=320, help="image width in pixels (default 320)")
    parser.add_argument("--height", type=int, default=96, help="image height in pixels (default 96)")
    parser.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    parser.add_argument("--splits", nargs="+", default=["train", "val", "test"],
                        help="split files to write; whole sequences are assigned to one split each")
    parser.add_argument("--workers", type=int, default=1,
                        help="processes rendering clips in parallel (same files; default 1)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run(args: argparse.Namespace) -> int:
    """Render and write; prints where the data went. User errors raise UserError."""
    check_output_dir(args.out, "--out")  # before any rendering
    root = write_synthetic(args.out, condition=args.condition, sequences=args.sequences,
                           frames=args.frames, width=args.width, height=args.height, seed=args.seed,
                           splits=tuple(args.splits), progress=not args.no_progress,
                           workers=args.workers, scenes=args.scenes, camera=args.camera)
    print(f"wrote {args.sequences} x {args.frames} {args.condition} frames of {args.scenes} "
          f"({args.width}x{args.height}) to {root}")
    return 0
