"""The `physdepth` command line: `main` parses the arguments and runs one subcommand."""
from physdepth.cli.main import build_parser, main

__all__ = ["build_parser", "main"]
