"""CLI subcommands. Each module exposes ``register(subparsers)``; heavy imports happen
inside the command function so ``anatomap --help`` stays fast."""
