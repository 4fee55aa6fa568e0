"""GNSS spoofing on a simulated multirotor without the RVS: the rotor-drag velocity as the
pull test's evidence (docs/spoofing.md).

GIVEN the multirotor scenario (a MEMS quadcopter, rotor drag in a constant wind), its
radar altimeter and Doppler not given to KNS, the daemon's multirotor fusion
(config/loopback-multirotor.toml), GNSS on from the ground
WHEN the flight is flown through the fusion core nominally, and again with a 2 m/s drag-off
from 100 s (after the last leg, hovering)
THEN the nominal flight's pull statistic stays far below the alarm (no false alarm), and
the drag-off is named as the rotor-drag velocity's disagreement: counted, announced at
critical and the mode left at the detection itself (between GNSS epochs), GNSS refused
after; the filter rolled back to before the estimated onset and re-run without GNSS, which
takes the spoof's pull off the solution (against the same flight without the rollback).
"""
from dataclasses import replace
from pathlib import Path

import numpy as np

from kns_service.fusion import FusionCore
from kns_service.logreplay import load_fusion_config
from kns_service.nav import earth
from drivers.samples import DopplerVelocity, RadarAltitude
from sim_link.emulator import ground_hold
from sim_link.scenario import load_scenario
from sim_link.sensors.spoofer import GnssThreat
from sim_link.stream import SimulatedFlight

ONSET_S, END_S = 100.0, 145.0              # flight time with the 15 s ground hold
CONFIG = Path(__file__).resolve().parents[2] / "config" / "loopback-multirotor.toml"


def _fly(threat, rollback_max_s=None, end_s=END_S):
    scn = load_scenario("multirotor")
    scn = replace(scn, trajectory=replace(scn.trajectory, duration_s=end_s + 1.0),
                  timeline=replace(scn.timeline, gnss_outage=(),
                                   gnss_threat=() if threat is None else (threat,)))
    scn = ground_hold(scn, scn.initial.alignment_s, gnss_on_ground=True)
    cfg = load_fusion_config(CONFIG)
    if rollback_max_s is not None:
        cfg = replace(cfg, filter=replace(cfg.filter, spoofing=replace(
            cfg.filter.spoofing, rollback_max_s=rollback_max_s)))
    core = FusionCore(cfg)
    sim = SimulatedFlight(scn, seed=1)
    notices, err = [], []
    for t_s, sample in sim.samples():
        if t_s > end_s:
            break
        if not isinstance(sample, (DopplerVelocity, RadarAltitude)):
            core.push(sample, t_s)
            notices += core.notices
            core.notices.clear()
            if sample.source == "sim/imu" and t_s >= ONSET_S and round(t_s * 100) % 10 == 0:
                sol = core.solution()
                st = sim.traj.state_at(np.array([t_s]))      # 10 Hz
                e = earth.position_error_ned_m(
                    np.array([sol.lat_rad]), np.array([sol.lon_rad]), np.array([sol.h_m]),
                    st.lat_rad, st.lon_rad, st.h_m)
                err.append((t_s, float(np.hypot(*e[0, :2])), sol.reset_counter))
    assert core.counters["drag"] > 500
    return core, notices, np.array(err)


def test_rotor_drag_velocity_is_pull_evidence_without_false_alarms():
    nominal, _, _ = _fly(None)
    assert not nominal.spoof.detections[0] and nominal.counters["spoofing_detections"] == 0
    assert 0.5 < nominal.spoof.g_max[0] < 0.5 * nominal.spoof.cfg.threshold, nominal.spoof.g_max
    threat = GnssThreat(kind="drag_off", start_s=ONSET_S, rate_mps=2.0, azimuth_deg=90.0)
    core, notices, err = _fly(threat)
    t_det = core.spoof.detected_s[0]
    assert ONSET_S < t_det <= END_S, core.spoof.detected_s
    assert "rotor-drag velocity disagrees with GNSS" in core.spoof.evidence[0]
    assert core.gnss.refused_epochs[0] > 10
    # the pull test fires on an IMU sample (the drag's window), not a GNSS epoch: still
    # counted, announced and the mode left then
    crit = [n for n in notices if n[1] == "critical"]
    assert len(crit) == 1 and crit[0][0] == t_det and "gnss spoofing suspected" in crit[0][2]
    assert core.counters["spoofing_detections"] == 1
    left = [t for t in core.modes.transitions if t.old == "gnss"]
    assert left and left[-1].t_s == t_det and "gnss spoofing suspected" in left[-1].reason
    # rolled back: one position step, announced with its size; the pull is off the solution
    back = [n for n in notices if "rolled back to" in n[2]]
    assert core.counters["rollbacks"] == 1 and len(back) == 1 and back[0][0] == t_det
    assert err[err[:, 0] >= t_det][0, 2] == err[err[:, 0] < t_det][-1, 2] + 1  # reset_counter
    # (measured: at the detection 15.6 m against 19.8 m kept, the worst in the 10 s after
    # it 18.7 m against 29.0 m; the 2 m/s drag-off is found 28 s after its onset)
    _, _, err_kept = _fly(threat, rollback_max_s=0.0, end_s=t_det + 10.0)
    rolled, kept = err[err[:, 0] >= t_det, 1], err_kept[err_kept[:, 0] >= t_det, 1]
    assert kept[0] > 10.0                                # followed: the pull at detection
    rolled = rolled[:len(kept)]                          # the same 10 s
    assert rolled[0] < 0.85 * kept[0] and rolled.max() < 0.8 * kept.max(), (rolled, kept)
