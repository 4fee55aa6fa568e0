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
after.
"""
from dataclasses import replace
from pathlib import Path


from kns_service.fusion import FusionCore
from kns_service.logreplay import load_fusion_config
from drivers.samples import DopplerVelocity, RadarAltitude
from sim_link.emulator import ground_hold
from sim_link.scenario import load_scenario
from sim_link.sensors.spoofer import GnssThreat
from sim_link.stream import SimulatedFlight

ONSET_S, END_S = 100.0, 145.0              # flight time with the 15 s ground hold
CONFIG = Path(__file__).resolve().parents[2] / "config" / "loopback-multirotor.toml"


def _fly(threat):
    scn = load_scenario("multirotor")
    scn = replace(scn, trajectory=replace(scn.trajectory, duration_s=END_S + 1.0),
                  timeline=replace(scn.timeline, gnss_outage=(),
                                   gnss_threat=() if threat is None else (threat,)))
    scn = ground_hold(scn, scn.initial.alignment_s, gnss_on_ground=True)
    core = FusionCore(load_fusion_config(CONFIG))
    notices = []
    for t_s, sample in SimulatedFlight(scn, seed=1).samples():
        if t_s > END_S:
            break
        if not isinstance(sample, (DopplerVelocity, RadarAltitude)):
            core.push(sample, t_s)
            notices += core.notices
            core.notices.clear()
    assert core.counters["drag"] > 500
    return core, notices


def test_rotor_drag_velocity_is_pull_evidence_without_false_alarms():
    nominal, _ = _fly(None)
    assert not nominal.spoof.detections[0] and nominal.counters["spoofing_detections"] == 0
    assert 0.5 < nominal.spoof.g_max[0] < 0.5 * nominal.spoof.cfg.threshold, nominal.spoof.g_max
    core, notices = _fly(GnssThreat(kind="drag_off", start_s=ONSET_S, rate_mps=2.0,
                                    azimuth_deg=90.0))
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
