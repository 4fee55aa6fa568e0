"""The outage schedule of benchmarks/real_logs_table.py for the replay tests: 30 s GNSS
outages every 60 s in two runs, the second 30 s after the first, so the windows tile the
flight every 30 s from ``first_s``."""
from __future__ import annotations

import numpy as np

from kns_service.logreplay import Outage, ReplayOptions, replay_log

OUTAGE_S, PERIOD_S = 30.0, 60.0


def tiled_outage_ends(log, cfg, first_s: float, duration_s: float):
    """(KNS drift m, dead-reckoning drift m, KNS horizontal sigma m), each (N,), at the
    end of every window in which KNS has a solution."""
    ends = []
    for phase in (0.0, OUTAGE_S):
        starts = np.arange(first_s + phase, duration_s - OUTAGE_S, PERIOD_S)
        r = replay_log(log, cfg, ReplayOptions(outages=tuple(Outage(float(t), OUTAGE_S)
                                                             for t in starts)))
        ends += [(o.kns_drift_h_m, o.dr_drift_h_m, o.kns_sigma_h_m) for o in r.outages
                 if np.isfinite(o.kns_drift_h_m)]
    return np.array(ends).T
