"""The ``kns`` command line: the subcommands live in ``kns_service.commands``.

Every fault of the user's input — an argument (checked while parsing:
``kns_service.commands.argtypes``), a configuration, scenario or profile file, a log — is
one line on stderr naming the thing at fault, exit status 2; never a traceback
(docs/cli_errors.md lists them)."""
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

EXIT_USAGE = 2
EXIT_BROKEN_PIPE = 128 + 13          # as a shell reports a tool ended by SIGPIPE
EXIT_INTERRUPTED = 128 + 2


class Parser(argparse.ArgumentParser):
    """argparse with each error as one line (``kns montecarlo: argument --runs: expected
    an integer in [1, 10000], got '-5'``), exit status 2, without the usage block."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: {message}\n")


def version() -> str:
    """The installed distribution's version ("unknown" when running from a bare source tree)."""
    from importlib.metadata import PackageNotFoundError, version as dist_version
    try:
        return dist_version("kns")
    except PackageNotFoundError:
        return "unknown (not installed)"


def main(argv=None) -> int:
    try:
        rc = _run(argv)
        sys.stdout.flush()                      # a closed pipe shows here, not at exit
        return rc
    except BrokenPipeError:
        # the reader left (kns check-config FILE | head -1): nothing more to write; stdout
        # goes to /dev/null so that the interpreter's final flush does not fail again
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_BROKEN_PIPE


def _run(argv) -> int:
    parser = Parser(prog="kns", description="KNS integrated navigation")
    parser.add_argument("--version", action="version", version=f"kns {version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in MODULES:
        importlib.import_module(f"kns_service.commands.{name}").register(sub)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:                   # --help, --version, or a bad argument (one line)
        return exc.code
    logging.basicConfig(level=logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args) or 0
    except ConfigError as exc:
        print(f"kns {args.command}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"kns {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
