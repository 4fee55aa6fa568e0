"""``kns montecarlo``: the simulation bench."""
from __future__ import annotations

MAX_RUNS = 10000            # 11 times the paper's 880: about 20 min on 2 cores
MAX_WORKERS = 64


def filter_configs(name: str, scn, belief: str = "datasheet"):
    """The bench's filter configurations: ``full`` (by default with its sensor beliefs
    taken from the scenario's IMU datasheet, and gyro misalignment states where there is
    no RVS) and ``paper``."""
    from dataclasses import replace

    from ..nav.filter import FilterConfig
    with_rvs = scn.timeline.rvs_on_s is not None
    full = replace(FilterConfig(), rvs_states=with_rvs)
    if belief == "datasheet":
        # the misalignment states cost 20 % more time: the RVS filter (7 states more) keeps
        # within its 60 s budget for 230 runs without them
        full = replace(full, gyro_misalignment=not with_rvs,
                       model=scn.imu.datasheet_belief(full.model))
    paper = replace(FilterConfig.paper(), rvs_states=with_rvs)
    return {"full": [full], "paper": [paper], "both": [full, paper]}[name]


def run_bench(args) -> int:
    from sim_link.montecarlo import run_montecarlo
    from sim_link.report import gnss_table, rvs_table, table_markdown, write_report

    scn = args.scenario
    if scn.trajectory.multirotor is not None:
        from ..configschema import ConfigError
        raise ConfigError(f"scenario {scn.name!r} is a multirotor flight: the Monte Carlo bench "
                          "has no rotor-drag model; fly it with kns demo or kns emulate")
    tables, results = [], []
    with_rvs = scn.timeline.rvs_on_s is not None
    for fcfg in filter_configs(args.config, scn, args.belief):
        res, wall = run_montecarlo(scn, fcfg, args.runs, seed=args.seed, workers=args.workers,
                                   show_progress=not args.quiet)
        make_table = rvs_table if with_rvs else gnss_table
        tables.append(make_table(res, scn, fcfg, args.runs, args.seed, wall))
        results.append(res)
    paths = write_report(tables, results, scn, args.out)
    print(table_markdown(tables))
    print("written: " + ", ".join(str(p) for p in paths))
    return 0


def register(sub) -> None:
    from . import argtypes

    p = sub.add_parser("montecarlo", help="Monte Carlo simulation bench")
    p.add_argument("--scenario", required=True, type=argtypes.scenario,
                   help="scenario name (config/scenarios) or TOML file")
    p.add_argument("--runs", type=argtypes.integer(1, MAX_RUNS), default=880,
                   help=f"realizations, 1 to {MAX_RUNS} (default 880)")
    p.add_argument("--config", choices=("paper", "full", "both"), default="both")
    p.add_argument("--belief", choices=("datasheet", "default"), default="datasheet",
                   help="full filter's sensor belief: from the scenario's IMU datasheet "
                        "(with gyro misalignment states without RVS), or the FilterConfig "
                        "defaults")
    p.add_argument("--workers", type=argtypes.integer(1, MAX_WORKERS), default=2,
                   help=f"worker processes, 1 to {MAX_WORKERS} (default 2)")
    p.add_argument("--seed", type=argtypes.seed, default=1,
                   help=f"0 to {argtypes.SEED_MAX} (default 1)")
    p.add_argument("--out", type=argtypes.out_dir, required=True,
                   help="report directory (created; checked before the runs)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run_bench)
