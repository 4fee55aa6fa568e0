"""The ``kns`` command line."""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from .configschema import ConfigError


def _filter_configs(name: str):
    from .nav.filter import FilterConfig
    return {"full": [FilterConfig()], "paper": [FilterConfig.paper()],
            "both": [FilterConfig(), FilterConfig.paper()]}[name]


def cmd_montecarlo(args) -> int:
    from sim_link.montecarlo import run_montecarlo
    from sim_link.report import gnss_table, table_markdown, write_report
    from sim_link.scenario import load_scenario

    scn = load_scenario(args.scenario)
    tables, results = [], []
    for fcfg in _filter_configs(args.config):
        res, wall = run_montecarlo(scn, fcfg, args.runs, seed=args.seed, workers=args.workers,
                                   show_progress=not args.quiet)
        tables.append(gnss_table(res, scn, fcfg, args.runs, args.seed, wall))
        results.append(res)
    paths = write_report(tables, results, scn, args.out)
    print(table_markdown(tables))
    print("written: " + ", ".join(str(p) for p in paths))
    return 0


def cmd_demo(args) -> int:
    """Until the daemon exists: a small Monte Carlo of paper-gnss through the full filter,
    with the inertial phase, the GNSS reset and the fusion, summarised against truth."""
    args.scenario, args.config = "paper-gnss", args.config or "full"
    print(f"KNS demo: {args.runs} simulated paper-gnss flights (1300 s at 100 Hz IMU) through "
          "the SINS+GNSS filter; pure inertial until GNSS-on at 150 s.")
    return cmd_montecarlo(args)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="kns", description="KNS integrated navigation")
    sub = parser.add_subparsers(dest="command", required=True)

    mc = sub.add_parser("montecarlo", help="Monte Carlo simulation bench")
    mc.add_argument("--scenario", required=True, help="scenario name or TOML path")
    mc.add_argument("--runs", type=int, default=880)
    mc.add_argument("--config", choices=("paper", "full", "both"), default="both")
    mc.add_argument("--workers", type=int, default=2)
    mc.add_argument("--seed", type=int, default=1)
    mc.add_argument("--out", type=Path, required=True)
    mc.add_argument("--quiet", action="store_true", help="no progress bar")
    mc.set_defaults(func=cmd_montecarlo)

    demo = sub.add_parser("demo", help="the main job on an embedded default")
    demo.add_argument("--runs", type=int, default=16)
    demo.add_argument("--workers", type=int, default=2)
    demo.add_argument("--seed", type=int, default=1)
    demo.add_argument("--config", choices=("paper", "full", "both"), default=None)
    demo.add_argument("--out", type=Path, default=Path("out/demo"))
    demo.add_argument("--quiet", action="store_true")
    demo.set_defaults(func=cmd_demo)

    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"kns: configuration error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
