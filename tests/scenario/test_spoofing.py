"""GNSS spoofing on a simulated flight with the RVS, through the fusion core: a drag-off
the Doppler refutes, and a receiver that flags spoofing itself. Each is named, GNSS is
refused with the reason in the mode change, and the solution stays on the true track."""
from dataclasses import replace

import numpy as np
import pytest

from kns_service.fusion import FusionConfig, FusionCore
from kns_service.nav import earth
from sim_link.scenario import load_scenario
from sim_link.sensors.spoofer import GnssThreat
from sim_link.stream import SimulatedFlight
from sim_link.trajectory import Segment

ONSET_S, END_S = 200.0, 280.0           # the onset in a cruise leg


def _fly(threat=None, flag_from_s=None):
    scn = load_scenario("paper-rvs")
    scn = replace(scn,
                  trajectory=replace(scn.trajectory, heading_deg=60.0, segment=(
                      Segment("hold", duration_s=40.0),) + scn.trajectory.segment),
                  timeline=replace(scn.timeline, gnss_on_s=0.0, gnss_lost_s=None,
                                   gnss_threat=() if threat is None else (threat,)))
    sim = SimulatedFlight(scn, seed=2)
    core = FusionCore(FusionConfig(terrain=replace(FusionConfig().terrain,
                                                   elevation_m=scn.rvs.terrain_elevation_m)))
    err, notices = [], []
    for t_s, sample in sim.samples():
        if t_s > END_S:
            break
        if flag_from_s is not None and sample.source == "sim/gnss" and t_s >= flag_from_s:
            sample = replace(sample, spoofing_state=2)
        core.push(sample, t_s)
        notices += core.notices
        core.notices.clear()
        sol = core.solution()
        if sample.source == "sim/imu" and sol is not None and round(t_s * 100) % 50 == 0:
            st = sim.traj.state_at(np.array([t_s]))
            e = earth.position_error_ned_m(np.array([sol.lat_rad]), np.array([sol.lon_rad]),
                                           np.array([sol.h_m]), st.lat_rad, st.lon_rad, st.h_m)
            err.append((t_s, float(np.hypot(*e[0, :2])), sol.gnss_spoofed))
    return core, np.array(err), notices


@pytest.mark.slow
def test_a_drag_off_is_refused_named_and_flown_through():
    core, err, notices = _fly(GnssThreat(kind="drag_off", start_s=ONSET_S, rate_mps=0.5,
                                         azimuth_deg=200.0))
    crit = [n for n in notices if n[1] == "critical" and "gnss spoofing suspected" in n[2]]
    assert len(crit) == 1, notices
    assert ONSET_S < crit[0][0] <= ONSET_S + 20.0
    assert "Doppler velocity" in crit[0][2]
    onset = core.spoof.onset_s[0]
    assert ONSET_S - 5.0 <= onset <= crit[0][0]
    tr = [t for t in core.modes.transitions if t.t_s >= ONSET_S]
    assert tr and tr[0].old == "gnss" and tr[0].new == "rvs"
    named = [t for t in tr if t.reason.startswith("gnss spoofing suspected: ")]
    assert named and named[0].new == "rvs" and named[0].t_s == crit[0][0], tr
    assert all(t.new == "rvs" for t in tr), tr            # refused: no way back to GNSS
    after = err[err[:, 0] >= ONSET_S]
    assert after[:, 1].max() < 10.0, after[:, 1].max()
    assert after[-1, 2]                                    # still refused, and reported
    assert core.gnss.refused_epochs[0] > 50


@pytest.mark.slow
def test_the_receivers_own_spoofing_flag_is_evidence():
    core, err, notices = _fly(flag_from_s=ONSET_S)
    crit = [n for n in notices if n[1] == "critical"]
    assert crit and "the receiver reports spoofing (spoofDetState 2)" in crit[0][2]
    assert crit[0][0] == pytest.approx(ONSET_S, abs=1.0)
    assert core.spoof.readmissions[0] == 0                 # never while it flags
    assert err[err[:, 0] >= ONSET_S][:, 1].max() < 10.0
