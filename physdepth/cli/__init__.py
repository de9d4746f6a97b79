"""The `physdepth` command line: `main` parses the arguments and runs one subcommand."""
from physdepth.cli.dispatch import build_parser, main

__all__ = ["build_parser", "main"]
