"""One module per ``jsnake`` subcommand; each defines ``register(subparsers)``."""
