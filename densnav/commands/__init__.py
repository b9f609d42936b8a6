"""One module per ``densnav`` subcommand, each exposing ``register(subparsers)``."""
