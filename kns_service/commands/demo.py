"""``kns demo``: the main job on an embedded default. Until the daemon and the emulator
exist: a small Monte Carlo of paper-gnss through the full filter."""
from __future__ import annotations

from pathlib import Path


def run_demo(args) -> int:
    from .montecarlo import run_bench
    args.scenario, args.config = "paper-gnss", "full"
    print(f"KNS demo: {args.runs} simulated paper-gnss flights (1300 s at 100 Hz IMU) through "
          "the SINS+GNSS filter; pure inertial until GNSS-on at 150 s.")
    return run_bench(args)


def register(sub) -> None:
    p = sub.add_parser("demo", help="the main job on an embedded default")
    p.add_argument("--runs", type=int, default=16)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", type=Path, default=Path("out/demo"))
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=run_demo)
