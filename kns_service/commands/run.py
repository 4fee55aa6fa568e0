"""``kns run --config FILE``: the daemon (what systemd starts). SIGTERM and SIGINT shut it
down cleanly: transports closed, recorder flushed, ``STOPPING=1`` to systemd, exit 0.
Exit 2 for a configuration error, or a link ``kns check-config`` refuses (one line naming
the file and the key), 1 when an input cannot be opened."""
from __future__ import annotations

import asyncio
import logging
import os
import signal
import sys
from pathlib import Path


def configure_logging(cfg) -> None:
    """Log level and format from the [logging] table (stderr; the journal under systemd)."""
    fmt = cfg.format
    if fmt == "auto":
        fmt = "plain" if os.environ.get("JOURNAL_STREAM") else "timestamped"
    pattern = ("%(levelname)s %(name)s: %(message)s" if fmt == "plain"
               else "%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.basicConfig(level=getattr(logging, cfg.level), format=pattern, stream=sys.stderr,
                        force=True)


def run(args) -> int:
    from ..app import App, StartupError
    from ..config import check_links, load_config

    cfg = load_config(args.config)
    configure_logging(cfg.logging)
    log = logging.getLogger("kns")
    for warning in check_links(cfg):
        log.warning("%s", warning)
    log.info("kns run: configuration %s (%d inputs)", args.config, len(cfg.inputs))
    app = App(cfg, stats_path=args.stats)

    async def main() -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, app.request_stop, f"received {signal.Signals(sig).name}")
        await app.run()

    try:
        asyncio.run(main())
    except StartupError as exc:
        log.error("%s", exc)
        return 1
    return 0


def register(sub) -> None:
    from . import argtypes

    p = sub.add_parser("run", help="the navigation daemon (what systemd starts)")
    p.add_argument("--config", required=True, type=Path,
                   help="TOML configuration file (or a shipped example's name: loopback)")
    p.add_argument("--stats", type=argtypes.out_file, default=None,
                   help="write every counter as JSON to this file at exit")
    p.set_defaults(func=run)
