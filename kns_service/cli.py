"""The ``kns`` command line: the subcommands live in ``kns_service.commands``."""
from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

# The filter multiplies many small matrices: BLAS threads only contend with each other
# and with the worker processes (5x slower under load). Set before numpy is imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from .commands import MODULES
from .configschema import ConfigError


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="kns", description="KNS integrated navigation")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in MODULES:
        try:
            module = importlib.import_module(f"kns_service.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"kns_service.commands.{name}":
                raise
            continue                                    # not built yet
        module.register(sub)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args) or 0
    except ConfigError as exc:
        print(f"kns: configuration error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
