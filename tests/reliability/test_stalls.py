"""Stalls of the flight-controller link: frames held, then delivered in a burst with their
device time stamps continuous (a stalled link, a starved process, kernel buffering).

GIVEN the fault matrix's flight (the paper-rvs vehicle, GNSS all along) at x10, the real
daemon and the emulator over loopback UDP, the fault proxy between them
WHEN the FC link stalls for 0.5, 1.5 and 5 wall seconds (5, 15 and 50 s of flight), its
frames then released at once
THEN no clock model restarts (lateness is not a restart), nothing is lost, the backlog is
caught up with its stale outputs skipped (no output is stamped inside a held span, the
span the proxy measured in flight time; outputs resume within 2.5 held spans of its end),
and the horizontal error of every output at its own time stamp stays within 2.5 m of
truth (this flight's GNSS alone is 1.5-1.9 m off before the first stall).
"""
from __future__ import annotations

import re

import numpy as np
import pytest

from sim_link.faults import Fault
from sim_link.loopback_flight import LOOPBACK, fault_flight_scenario, fly

pytestmark = pytest.mark.skipif(not LOOPBACK.exists(), reason="config/loopback.toml missing")

SPEEDUP = 10.0
HOLD_S = 12.0
STALLS = ((30.0, 0.5), (70.0, 1.5), (110.0, 5.0))     # (s of motion, wall s held)
MOTION_S = 300.0                                      # room for the last catch-up bound
SETTLED_S = 20.0                                      # errors judged from here (s of motion)
BOUND_M = 2.5
# resumed within this many held spans of a span's end. The catch-up is CPU bound: at x10
# the inputs take ~0.2 of a core, and beside three busy loops on two cores the daemon
# resumed 1.4 held spans after each of the three stalls
CATCH_UP_SPANS = 2.5


def test_link_stalls_are_lateness_not_clock_restarts(tmp_path):
    # a window of 1 s of flight (0.1 wall s, shorter than any hold: one burst each) that a
    # datagram falls in even from a starved emulator
    faults = tuple(Fault("burst", t, 1.0, value=hold) for t, hold in STALLS)
    r = fly(fault_flight_scenario(MOTION_S), tmp_path, speedup=SPEEDUP, hold_s=HOLD_S, faults=faults,
            overrides={"fusion": {"alignment": {"static_s": 10.0}},
                       "output": {"global_position_rate_hz": 50.0}}, timeout_s=150.0)
    assert r.returncode == 0, r.log[-3000:]
    assert r.report["completed"]
    assert r.proxy.applied["burst"] > 2000                   # 50 s of flight (fewer: a busy emulator)
    # no restart: neither a clock model nor the fusion timeline
    assert not re.search(r"restart", r.log), re.findall(r".*restart.*", r.log)[:3]
    assert r.stats["aligner"]["timeline_restarts"] == 0
    assert all(c["restarts"] == 0 for c in r.stats["clocks"].values()), r.stats["clocks"]
    # nothing lost: not in the kernel, not in the transport, not in the reorder window
    fc = r.stats["transports"]["fc"]
    assert fc["rx_dropped_kernel"] == 0 and fc["rx_dropped"] == 0
    assert r.stats["aligner"]["late_dropped"] == 0 and r.stats["core"]["imu_gap"] == 0
    # the backlog was caught up: its stale chunks built no outputs
    assert r.stats["pipeline"]["stale_chunks"] > 1000
    # every output within 2 m of truth at its own time stamp
    rows = r.emulator.scorer.series("global_position_int")
    t_m = rows[:, 0] - HOLD_S
    settled = t_m >= SETTLED_S
    err_h = rows[settled, 1]
    # 50 Hz wall at x10: <= 5 per s of flight; a starved daemon builds fewer (it lags)
    assert settled.sum() > 30
    assert np.nanmax(err_h) <= BOUND_M, f"max horizontal error {np.nanmax(err_h):.2f} m"
    # the outputs went quiet over each held span and its catch-up, and resumed in bounded
    # time (the spans in flight time as the emulator flew them: a starved emulator flies
    # less than hold x speed-up)
    assert len(r.proxy.bursts) == len(STALLS), r.proxy.bursts
    for t0, t1 in r.proxy.bursts:
        assert t1 + CATCH_UP_SPANS * (t1 - t0) < MOTION_S
        quiet = t_m[(t_m > t0) & (t_m < t1)]
        assert quiet.size == 0, f"{quiet.size} outputs stamped inside the stall {t0:.1f}-{t1:.1f} s"
        resumed = t_m[t_m >= t1]
        assert resumed.size and resumed[0] <= t1 + CATCH_UP_SPANS * (t1 - t0), \
            f"not caught up after the stall {t0:.1f}-{t1:.1f} s: next output at {resumed[:1]} s"
