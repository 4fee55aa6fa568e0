"""Monte Carlo speed: all runs of paper-gnss (full filter) as batches across worker
processes, against the same work done one realization at a time (measured on a few
single runs, scaled to the full count). Prints one JSON object."""
import json
import os
import sys
import time

from kns_service.nav.filter import FilterConfig
from sim_link.montecarlo import run_batch, run_montecarlo
from sim_link.scenario import load_scenario

RUNS = int(os.environ.get("KNS_BENCH_RUNS", "880"))
SINGLE_SAMPLES = int(os.environ.get("KNS_BENCH_SINGLE", "3"))


def main():
    scn = load_scenario("paper-gnss")
    fcfg = FilterConfig()
    _, batched_s = run_montecarlo(scn, fcfg, RUNS, seed=1, workers=2, show_progress=False)
    t0 = time.perf_counter()
    for i in range(SINGLE_SAMPLES):
        run_batch(scn, fcfg, 1, seed=100 + i)
    single_run_s = (time.perf_counter() - t0) / SINGLE_SAMPLES
    one_at_a_time_s = single_run_s * RUNS
    print(json.dumps({
        "benchmark": "montecarlo",
        "scenario": scn.name, "runs": RUNS,
        "duration_s": scn.trajectory.duration_s, "imu_rate_hz": scn.timeline.imu_rate_hz,
        "batched_wall_s": round(batched_s, 1), "workers": 2,
        "single_run_wall_s": round(single_run_s, 2),
        "one_at_a_time_wall_s_scaled": round(one_at_a_time_s, 1),
        "single_runs_measured": SINGLE_SAMPLES,
        "speedup": round(one_at_a_time_s / batched_s, 1),
        "cpu_count": os.cpu_count(), "python": sys.version.split()[0],
    }))


if __name__ == "__main__":
    main()
