"""The fault matrix: every fault of ``sim_link.faults`` on top of an accelerated flight of
the paper-rvs vehicle, the real daemon (``kns run``, a subprocess) and the emulator over
loopback UDP, byte-level faults through the fault proxy.

GIVEN the paper-rvs vehicle (its IMU, GNSS and RVS error models and terrain), 12 s on the
ground, then 185 s of flight: a take-off run to 45 m/s and alternating 90 deg turns and
cruise, GNSS all along; played at x5 (three flights of about 40 s wall)
WHEN each fault is injected in its own window of the flight (three flights of six or seven
faults, 22 s apart)
THEN for every fault: the daemon keeps running and exits cleanly; it counts the fault
(a counter of the stats file, at least as large as what was injected, where the fault
is countable) and logs it; the horizontal error (GLOBAL_POSITION_INT against truth)
stays within the stated bound during the fault and the 10 s after it; it reports the
degradation where the fault takes data away (mode leaves ``gnss``, a source lost, a
larger reported sigma, outputs pausing); and it recovers: error under 10 m and mode
``gnss`` in the window before the next fault.

The figures measured are written to ``$KNS_FAULT_FIGURES`` (JSON) when set; docs/
reliability.md holds those of a reference run.
"""
from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from sim_link.faults import Fault
from sim_link.loopback_flight import LOOPBACK, fault_flight_scenario, fly

pytestmark = pytest.mark.skipif(not LOOPBACK.exists(), reason="config/loopback.toml missing")

SPEEDUP = 5.0                     # x5: the daemon keeps up with a quarter of a core (a busy machine)
HOLD_S = 12.0
MOTION_S = 185.0
FIRST_S, SPACING_S = 25.0, 22.0          # first fault window (s of motion), spacing
SETTLE_S = 10.0                          # the fault's window is judged until this after it
RECOVERED_M = 10.0                       # horizontal error bound once recovered, m
PACE_LAG_S = None                        # no pacing: a link fault stops the outputs, and a held flight would hold the fault window with it
OVERRIDES = {"fusion": {"alignment": {"static_s": 10.0},
                        # fixes the Doppler refutes (the 100 m step; stamps 0.5 s back,
                        # 22 m off) are spoofing to KNS: re-admitted after 2 s of
                        # agreement, to be back in gnss inside the faults' spacing
                        "filter": {"spoofing": {"readmit_s": 2.0}}},
             # at x5 a wall second is 5 s of flight: report sources silent for 1 s
             "health": {"log_period_s": 1.0, "source_timeout_s": 0.2},
             "output": {"global_position_rate_hz": 50.0}}      # 4 scored positions per s of flight


@dataclass(frozen=True)
class Case:
    """One fault of the matrix and what the daemon must show for it."""

    kind: str
    duration_s: float
    p: float = 1.0
    value: float = 0.0
    count: str = ""             # "codecs:<reason>" / "core:<key>" / "aligner:<key>" / "gate:<key>"
    at_least: str = "applied"   # "applied": >= the injected count; "one": >= 1
    log: str = ""               # regex a daemon log line must match
    bound_m: float = 10.0       # horizontal error bound during the fault and SETTLE_S after, m
    degraded: str = ""          # "mode" / "lost:<source>" / "sigma" / "pause" / "" (nothing lost)


FLIGHTS = {
    "bytes": (
        Case("drop", 8.0, p=0.2, count="codecs:lost_frames", log=r"rejected \d+ \(lost_frames\)"),
        Case("duplicate", 8.0, p=0.2, count="codecs:duplicate", log=r"rejected \d+ \(duplicate\)"),
        Case("reorder", 8.0, p=0.2, count="codecs:reordered", log=r"rejected \d+ \(reordered\)"),
        Case("jitter", 8.0, value=0.01, count="codecs:reordered", at_least="one",
             log=r"rejected \d+ \(reordered\)"),
        Case("burst", 8.0, value=0.1, count="", log=""),
        Case("garbage", 8.0, p=0.2, count="codecs:garbage_bytes", log=r"rejected \d+ \(garbage_bytes\)"),
        Case("crc", 8.0, p=0.2, count="codecs:crc", at_least="one", log=r"rejected \d+ \(crc\)"),
    ),
    "values": (
        Case("imu_nan", 5.0, p=0.1, count="codecs:non_finite", log=r"HIGHRES_IMU:0: rejected \d+ \(non_finite\)"),
        Case("gnss_nan", 5.0, count="codecs:non_finite", log=r"GPS_INPUT:0: rejected \d+ \(non_finite\)",
             degraded="mode"),
        Case("rvs_inf", 5.0, count="codecs:non_finite", log=r"OPTICAL_FLOW:0: rejected \d+ \(non_finite\)"),
        Case("imu_out_of_range", 5.0, p=0.1, value=600.0, count="codecs:out_of_range",
             log=r"HIGHRES_IMU:0: rejected \d+ \(out_of_range\)"),
        Case("gnss_out_of_range", 5.0, value=80_000.0, count="codecs:out_of_range",
             log=r"GPS_INPUT:0: rejected \d+ \(out_of_range\)", degraded="mode"),
        Case("gnss_vel_frozen", 8.0, count="codecs:stuck", at_least="one",
             log=r"GPS_INPUT:0: rejected \d+ \(stuck\)", degraded="mode"),
        Case("rvs_stuck", 8.0, count="codecs:stuck", at_least="one", log=r"OPTICAL_FLOW:0: rejected \d+ \(stuck\)"),
    ),
    "events": (
        Case("gnss_step", 8.0, value=100.0, count="core:spoofing_detections", at_least="one",
             log=r"gnss spoofing suspected", degraded="mode"),
        Case("imu_gap", 0.5, count="core:imu_gap_bridged", at_least="one", log=r"", degraded="sigma"),
        Case("timestamp_back", 5.0, value=0.5, count="aligner:imu_not_increasing", at_least="one", log=r""),
        Case("timestamp_jump", 5.0, value=30.0, count="aligner:timeline_restarts", at_least="one",
             log=r"primary IMU fc/HIGHRES_IMU:0: device clock restarted"),
        Case("device_disconnect", 8.0, count="", log=r"KNS source fc/GPS_INPUT:0 back",
             degraded="lost:fc/GPS_INPUT:0"),
        # 2 s of flight unseen, entering a turn: bridged by holding the rates
        Case("fc_link_loss", 2.0, count="core:imu_gap_bridged", at_least="one",
             log=r"KNS source fc/HIGHRES_IMU:0 lost", bound_m=25.0, degraded="pause"),
    ),
}


def fault_scenario():
    """paper-rvs, shortened: a take-off run and alternating 90 deg turns, GNSS all along."""
    return fault_flight_scenario(MOTION_S)


def _count(stats: dict, key: str) -> int:
    table, _, name = key.partition(":")
    if table == "codecs":
        return sum(c.get(name, 0) for c in stats["codecs"].values())
    return int(stats[table].get(name, 0))


def _mode_at(modes: list[dict], t_s: float) -> str:
    """The announced mode at ``t_s`` (s of motion)."""
    m = "align"
    for e in modes:
        if e["t_motion_s"] is not None and e["t_motion_s"] <= t_s:
            m = e["mode"]
    return m


def _check(case: Case, k: int, r) -> dict:
    """Check one fault of a flight (AssertionError naming what failed); its figures."""
    t0 = FIRST_S + k * SPACING_S
    t1 = t0 + case.duration_s
    applied = (r.proxy.applied if r.proxy is not None and case.kind in r.proxy.applied
               else r.emulator.faults.applied)[case.kind]
    assert applied > 0, "the fault was not injected"

    # counted (at least what was injected, where each injected item is one count) and logged
    counted = _count(r.stats, case.count) if case.count else None
    if case.count:
        assert counted >= (applied if case.at_least == "applied" else 1), (case.count, counted, applied)
    if case.log:
        assert re.search(case.log, r.log), f"no log line {case.log!r}"

    rows = r.emulator.scorer.series("global_position_int")
    t_m = rows[:, 0] - HOLD_S
    during = (t_m >= t0) & (t_m < t1 + SETTLE_S)
    after = (t_m >= t1 + SETTLE_S) & (t_m < t0 + SPACING_S)
    err_h = rows[:, 1]
    assert during.sum() > 10 and after.sum() > 10, "too few outputs scored"
    max_during = float(np.nanmax(err_h[during]))
    assert max_during < case.bound_m, f"error {max_during:.1f} m >= bound {case.bound_m} m"

    # the degradation is reported while it lasts
    modes = r.report["modes"]
    if case.degraded == "mode":
        seen = {e["mode"] for e in modes if t0 <= (e["t_motion_s"] or -1) < t1 + 4.0}
        assert seen - {"gnss"}, f"mode stayed gnss: {modes}"
    elif case.degraded.startswith("lost:"):
        src = case.degraded.partition(":")[2]
        assert re.search(rf"KNS source {re.escape(src)} lost", r.log), f"{src} not reported lost"
    elif case.degraded == "sigma":                                  # ODOMETRY's covariance
        odo = r.emulator.scorer.series("odometry")
        t_o = odo[:, 0] - HOLD_S
        sig = odo[:, 7]
        s_during = np.nanmax(sig[(t_o >= t0) & (t_o < t1 + 2.0)])
        # the median before: on a loaded machine a lagging daemon's aged outputs carry
        # brief sigma spikes of their own (aged() grows the covariance by the lag)
        s_before = np.nanmedian(sig[(t_o >= t0 - 8.0) & (t_o < t0)])
        assert s_during > 1.2 * s_before, f"reported sigma {s_before:.2f} -> {s_during:.2f} m"
    elif case.degraded == "pause":
        odo_t = rows[(t_m >= t0 - 1.0) & (t_m < t1 + 1.0), 0]
        assert np.max(np.diff(odo_t)) > 0.8 * case.duration_s, "outputs did not pause"

    # recovered before the next fault
    max_after = float(np.nanmax(err_h[after]))
    assert max_after < RECOVERED_M, f"not recovered: {max_after:.1f} m"
    assert _mode_at(modes, t0 + SPACING_S - 0.5) == "gnss", f"not back in gnss: {modes}"
    return {"applied": applied, "counted": counted, "counter": case.count,
            "max_err_h_m": round(max_during, 2), "bound_m": case.bound_m,
            "max_err_h_after_m": round(max_after, 2),
            "max_vel_err_mps": round(float(np.nanmax(rows[during, 3])), 2),
            "modes": [(round(e["t_motion_s"] - t0, 1), e["mode"]) for e in modes
                      if e["t_motion_s"] is not None and t0 <= e["t_motion_s"] < t0 + SPACING_S]}


def test_fault_matrix(tmp_path):
    """The three flights one after the other (one test: under pytest-xdist two flights
    in parallel would share the two cores), every fault checked, all failures reported."""
    figures, failures = {}, []
    for flight, cases in FLIGHTS.items():
        faults = tuple(Fault(c.kind, FIRST_S + k * SPACING_S, c.duration_s, p=c.p, value=c.value)
                       for k, c in enumerate(cases))
        r = fly(fault_scenario(), tmp_path / flight, speedup=SPEEDUP, hold_s=HOLD_S, faults=faults,
                overrides=OVERRIDES, timeout_s=300.0, pace_lag_s=PACE_LAG_S)
        # the daemon kept running through the whole flight and shut down cleanly
        assert r.returncode == 0, r.log[-3000:]
        assert r.report["completed"], r.report["t_played_s"]
        for k, case in enumerate(cases):
            try:
                figures[case.kind] = _check(case, k, r)
            except AssertionError as exc:
                failures.append(f"{case.kind}: {exc}")
    path = os.environ.get("KNS_FAULT_FIGURES")
    if path:
        Path(path).write_text(json.dumps(figures, indent=1))
    assert not failures, "\n".join(failures)
