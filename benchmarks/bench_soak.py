"""Soak benchmark: two hours of flight at x20 (6 min of wall time) -- the paper-rvs
vehicle on a racetrack (cruise and 180 deg turns), GNSS all along -- through the real
daemon. Prints one JSON object.

Shows: resident memory after warm-up (the first 60 s of wall time: imports, compilation,
the buffers filling) grows by less than 5 MB to the end; the horizontal error RMS of each
10-minute window of flight does not grow (under GNSS the error is bounded by the
receiver's own error; ``err_h_rms_m_by_window``).
"""
from __future__ import annotations

import json
import tempfile
from pathlib import Path

from loopback_measure import long_scenario, summarize

SPEEDUP, HOLD_S, FLIGHT_S = 20.0, 12.0, 7200.0


def main() -> dict:
    from sim_link.loopback_flight import fly
    with tempfile.TemporaryDirectory() as d:
        r = fly(long_scenario(FLIGHT_S), Path(d), speedup=SPEEDUP, hold_s=HOLD_S,
                overrides={"fusion": {"alignment": {"static_s": 10.0}}, "health": {"log_period_s": 60.0}},
                timeout_s=FLIGHT_S / SPEEDUP + 120.0, rss_period_s=2.0, duration_s=HOLD_S + FLIGHT_S)
    out = {"benchmark": "soak: 2 h of flight at x20",
           **summarize(r, hold_s=HOLD_S, speedup=SPEEDUP, warmup_wall_s=60.0, window_s=600.0)}
    growth = out["rss_mb"]["growth_after_warmup"]
    wins = list(out["err_h_rms_m_by_window"].values())
    out["targets"] = {"rss_growth_below_5_mb": growth is not None and growth < 5.0,
                      "error_not_accumulating": bool(wins) and max(wins[1:] or wins) < 2.0 * wins[0] + 1.0}
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
