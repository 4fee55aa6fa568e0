"""Load benchmark: every input at 10 times its nominal rate for 60 s of wall time -- the
emulator plays 600 s of the paper-rvs vehicle (racetrack, GNSS all along) at x10, so the
daemon receives HIGHRES_IMU at 1000 Hz, OPTICAL_FLOW + DISTANCE_SENSOR at 100 Hz and
GPS_INPUT at 10 Hz for a configuration tuned for 100 / 10 / 1 Hz. Prints one JSON object.

Shows: the daemon does not crash (clean exit); its memory stays bounded (RSS every 0.5 s);
its queues are bounded (the transport receive queues drop the oldest chunk when full,
counted in ``transport_rx_dropped``; the reorder window holds at most
``timing.max_pending`` samples, beyond which the oldest are forced into the core,
counted in ``forced``; samples later than ``late_drop_s`` are dropped, counted in
``late_dropped``); its outputs keep their configured wall rates (ODOMETRY 50 Hz,
GLOBAL_POSITION_INT 10 Hz, HEARTBEAT 1 Hz).
"""
from __future__ import annotations

import json
import tempfile
from pathlib import Path

from loopback_measure import long_scenario, summarize

SPEEDUP, HOLD_S, WALL_S = 10.0, 12.0, 60.0


def main() -> dict:
    from sim_link.loopback_flight import fly
    motion_s = SPEEDUP * WALL_S - HOLD_S
    with tempfile.TemporaryDirectory() as d:
        r = fly(long_scenario(motion_s), Path(d), speedup=SPEEDUP, hold_s=HOLD_S,
                overrides={"fusion": {"alignment": {"static_s": 10.0}}}, timeout_s=WALL_S + 60.0,
                rss_period_s=0.5, duration_s=HOLD_S + motion_s)
    out = {"benchmark": "load: inputs at 10x nominal for 60 s",
           **summarize(r, hold_s=HOLD_S, speedup=SPEEDUP, warmup_wall_s=10.0, window_s=60.0)}
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
