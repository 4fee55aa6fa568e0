"""``kns`` subcommands: one module each, with ``register(subparsers)`` adding its parser
and setting ``func``. :data:`MODULES` lists them in the order ``kns --help`` shows."""

MODULES = ("run", "check_config", "demo", "emulate", "montecarlo", "replay")
