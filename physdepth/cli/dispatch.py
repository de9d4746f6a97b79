"""`physdepth train | evaluate | predict | study | synth | export | ablate`: monocular depth for night, rain and fog.

Each subcommand lives in physdepth/cli/commands/<name>.py with `add_arguments(parser)` and
`run(args) -> int`. User errors print one line and exit with code 2, without a traceback.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import logging
import sys

from physdepth.constants import VERSION
from physdepth.errors import UserError

COMMANDS = {
    "train": "train a model (default: lite preset on synthetic night data, then evaluate)",
    "evaluate": "Eigen metrics of a model on a dataset, protocol printed beside the table",
    "predict": "depth for images, folders and videos (PNG colour map, .npy metres, 16-bit PNG, .ply)",
    "study": "attenuation-robustness study (Alg. 1) of one or more depth models",
    "synth": "write the synthetic adverse-condition world to disk in the generic folder format",
    "export": "export a trained model to ONNX with a parity check",
    "ablate": "train and evaluate the paper's ablation rows at equal budget",
    "demo": "local web demo (Gradio): depth, d_R, fog slider with AbsRel vs beta, depth video",
    "pretrain": "train the base network and the PPM on day-time depth: a local pretrained start",
    "cache": "show (info) or delete (clear) the on-disk cache of rendered synthetic samples",
}


def build_parser(command: str | None = None) -> tuple[argparse.ArgumentParser, dict]:
    """The parser of every shipped subcommand, and the modules loaded: only ``command``'s
    (``None``: all of them). Each command module imports what its work needs (torch, timm, ...),
    so loading one module, not ten, keeps `physdepth <command>` and `physdepth --help` quick."""
    parser = argparse.ArgumentParser(prog="physdepth", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=_version())
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    modules = {}
    for name, help_text in COMMANDS.items():
        module_name = f"physdepth.cli.commands.{name}"
        if importlib.util.find_spec(module_name) is None:
            continue  # a command not shipped in this build
        p = sub.add_parser(name, help=help_text, description=help_text)
        if command is None or name == command:
            # Lazy on purpose: a command's module (and its libraries) only when it runs.
            module = importlib.import_module(module_name)
            module.add_arguments(p)
            modules[name] = module
    return parser, modules


def _chosen(argv: list[str]) -> str | None:
    """The subcommand named on the command line: its first word that is one."""
    return next((word for word in argv if word in COMMANDS), None)


def _version() -> str:
    return f"physdepth {VERSION}"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser, modules = build_parser(_chosen(argv) or "")
    # `physdepth` alone prints the help and exits 0 (like git / pip): a bare command never starts
    # a long training by surprise; `physdepth train` is the main job.
    if not argv:
        parser.print_help()
        return 0
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    for noisy in ("lightning", "lightning.pytorch", "lightning.fabric"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(modules[args.command].run(args) or 0)
    except UserError as exc:
        print(f"physdepth {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"physdepth {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
