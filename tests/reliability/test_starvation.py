"""A daemon starved of CPU: stopped 100 ms in every 300 ms (SIGSTOP / SIGCONT) through a
whole flight, the way a busy companion computer's scheduler can leave it.

GIVEN the fault matrix's flight at x5 (GNSS all along), the real daemon and the emulator
WHEN the daemon is stopped for 100 ms of every 300 ms, from its start to the flight's end
THEN it lags and says so, never diverges: no clock restart, nothing lost, the backlogs
caught up with their stale outputs skipped; every output at its own time stamp within
3 m of truth; the reported covariance honest (mean position NEES of ODOMETRY <= 9, the
bar of `kns demo` under starvation); and the outputs that waited carry their age in a
grown covariance (their quality lower than that of the fresh ones).
"""
from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest

from sim_link.loopback_flight import LOOPBACK, fault_flight_scenario, fly

pytestmark = pytest.mark.skipif(not LOOPBACK.exists(), reason="config/loopback.toml missing")

STOPPED_S, PERIOD_S = 0.1, 0.3


def duty_cycle(proc) -> None:
    """Stop ``proc`` STOPPED_S in every PERIOD_S until it exits (a daemon thread)."""
    def run():
        time.sleep(2.0)                                   # let it import and bind
        while proc.poll() is None:
            try:
                os.kill(proc.pid, signal.SIGSTOP)
                time.sleep(STOPPED_S)
                os.kill(proc.pid, signal.SIGCONT)
            except ProcessLookupError:
                return
            time.sleep(PERIOD_S - STOPPED_S)
    threading.Thread(target=run, daemon=True).start()


def test_a_starved_daemon_lags_and_says_so(tmp_path):
    r = fly(fault_flight_scenario(120.0), tmp_path, speedup=5.0, hold_s=12.0, on_daemon=duty_cycle,
            overrides={"fusion": {"alignment": {"static_s": 10.0}}}, timeout_s=150.0)
    assert r.returncode == 0, r.log[-3000:]
    assert r.report["completed"]
    st = r.stats
    assert st["aligner"]["timeline_restarts"] == 0 and "restart" not in r.log
    assert st["transports"]["fc"]["rx_dropped_kernel"] == 0 and st["aligner"]["late_dropped"] == 0
    assert st["pipeline"]["stale_chunks"] > 100                 # it did fall behind, and caught up
    # its own lag is not the autopilot gone quiet, nor a stalled loop for systemd's watchdog
    assert "autopilot heartbeat lost" not in r.log and "fusion loop stalled" not in r.log
    odo = r.report["scores"]["odometry"]["all"]
    assert odo["pos_h_m"]["n"] > 300
    assert odo["nees_pos_mean"] <= 9.0, odo["nees_pos_mean"]
    rows = r.emulator.scorer.series("odometry")
    t_m = rows[:, 0] - 12.0
    flying = t_m > 20.0
    assert np.nanmax(rows[flying, 1]) < 3.0, np.nanmax(rows[flying, 1])
    # the outputs that waited in a stop are older: their covariance says so
    q = rows[flying, 6]
    assert q.min() < np.median(q), (q.min(), np.median(q))
