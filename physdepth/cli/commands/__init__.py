"""One module per `physdepth` subcommand, each with `add_arguments(parser)` and `run(args)`."""
