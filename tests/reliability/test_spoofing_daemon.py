"""GNSS spoofing through the daemon on loopback: the emulator drags the GNSS fix east at
0.5 m/s (position and velocity agreeing, as a spoofer makes them) for 60 s of a flight
with the RVS; the daemon says so at CRITICAL, leaves GNSS with the reason, rolls its
filter back to before the spoof and says how far that moved it, keeps its ODOMETRY /
GLOBAL_POSITION_INT on the true track, and re-admits GNSS once the spoofer stops and the
fixes agree with the INS again."""
import numpy as np
import pytest

from sim_link.faults import Fault
from sim_link.loopback_flight import LOOPBACK, fault_flight_scenario, fly

pytestmark = pytest.mark.skipif(not LOOPBACK.exists(), reason="config/loopback.toml missing")

SPEEDUP, HOLD_S = 5.0, 12.0
ONSET_S, SPOOF_S, RATE_MPS = 60.0, 60.0, 0.5
BOUND_M = 10.0                       # the bench's bar for a 0.5 m/s drag-off (docs/spoofing.md)
MAV_SEVERITY_CRITICAL = 2
OVERRIDES = {"fusion": {"alignment": {"static_s": 10.0}}}


def test_daemon_refuses_a_drag_off_and_says_so(tmp_path):
    r = fly(fault_flight_scenario(), tmp_path, speedup=SPEEDUP, hold_s=HOLD_S,
            faults=(Fault("gnss_drag_off", ONSET_S, SPOOF_S, value=RATE_MPS),),
            overrides=OVERRIDES, timeout_s=300.0, pace_lag_s=1.0)
    assert r.returncode == 0, r.log[-3000:]
    assert r.report["completed"]
    assert r.emulator.faults.applied["gnss_drag_off"] > 30
    assert r.stats["core"]["spoofing_detections"] >= 1

    texts = [e for e in r.emulator.scorer.statustext if "spoofing suspected" in e["text"]]
    assert texts and texts[0]["severity"] <= MAV_SEVERITY_CRITICAL, texts
    t_detect = texts[0]["t_s"] - HOLD_S
    assert ONSET_S <= t_detect <= ONSET_S + 20.0, t_detect
    modes = r.report["modes"]
    left = [e for e in modes if e["t_motion_s"] is not None
            and ONSET_S <= e["t_motion_s"] < ONSET_S + SPOOF_S and e["mode"] != "gnss"]
    assert left and left[0]["mode"] == "rvs", modes
    # the mode change says why: at once, or (GNSS already gated out) in a change to the
    # same mode when the spoofing is found
    why = [e["text"] for e in r.emulator.scorer.statustext
           if e["text"].startswith("KNS ") and "->rvs: gnss spoofing suspected" in e["text"]]
    assert why, [e["text"] for e in r.emulator.scorer.statustext]

    # rolled back to before the spoof: said, and one position step in ODOMETRY's counter
    assert r.stats["core"]["rollbacks"] == r.stats["core"]["spoofing_detections"]
    rolled = [e for e in r.emulator.scorer.statustext if "rolled back to" in e["text"]]
    assert rolled and rolled[0]["t_s"] >= texts[0]["t_s"], rolled

    rows = r.emulator.scorer.series("global_position_int")
    t_m = rows[:, 0] - HOLD_S
    spoofed = (t_m >= ONSET_S) & (t_m < ONSET_S + SPOOF_S)
    assert spoofed.sum() > 100
    worst = float(np.nanmax(rows[spoofed, 1]))
    assert worst < BOUND_M, f"error {worst:.1f} m during the spoof"
    # the spoofer gone, the receiver agrees with the INS: re-admitted, GNSS mode again
    back = [e for e in modes if e["t_motion_s"] is not None
            and e["t_motion_s"] >= ONSET_S + SPOOF_S and e["mode"] == "gnss"]
    assert back, modes
    assert "GNSS re-admitted" in r.log
