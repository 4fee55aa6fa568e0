"""The fusion core (the daemon's input gate) on one simulated flight: alignment, GNSS
acquisition with heading from velocity, modes and accuracy against truth."""
from dataclasses import replace

import numpy as np
import pytest

from kns_service.fusion import FusionConfig, FusionCore, quality_from_sigma
from kns_service.nav import earth
from sim_link.scenario import Outage, load_scenario
from sim_link.stream import SimulatedFlight
from sim_link.trajectory import Segment


def _flight(outage=None):
    scn = load_scenario("paper-gnss")
    segs = (Segment("hold", duration_s=40.0),) + scn.trajectory.segment[:5]
    tl = replace(scn.timeline, gnss_on_s=0.0,
                 gnss_outage=(outage,) if outage else ())
    return replace(scn, trajectory=replace(scn.trajectory, segment=segs, duration_s=320.0,
                                           heading_deg=120.0),
                   timeline=tl)


def _fly(scn):
    sim = SimulatedFlight(scn, seed=5, rvs=False)
    core = FusionCore(FusionConfig())
    errors = []
    for t_s, sample in sim.samples():
        core.push(sample, t_s)
        if sample.source == "sim/gnss":
            sol = core.solution()
            if sol is None:
                continue
            st = sim.traj.state_at(np.array([t_s]))
            e = earth.position_error_ned_m(sol.lat_rad, sol.lon_rad, sol.h_m,
                                           st.lat_rad[0], st.lon_rad[0], st.h_m[0])
            errors.append((t_s, sol.mode, np.linalg.norm(e[:2]), sol.quality))
    return core, errors


@pytest.mark.slow
def test_align_acquire_and_navigate_with_unknown_heading():
    core, errors = _fly(_flight())
    modes = [(t.old, t.new) for t in core.modes.transitions]
    assert modes[:2] == [("align", "inertial"), ("inertial", "gnss")]
    assert core.gnss.heading_pending[0] == False                   # aligned in motion
    late = [e for t, m, e, q in errors if t > 150]
    assert max(late) < 5.0
    assert core.solution().reset_counter >= 2                     # acquisition + heading
    assert min(q for t, m, e, q in errors if t > 150) > 50


@pytest.mark.slow
def test_gnss_outage_goes_inertial_and_comes_back():
    core, errors = _fly(_flight(Outage(200.0, 30.0)))
    modes = [(round(t.t_s), t.old, t.new) for t in core.modes.transitions]
    assert any(new == "inertial" and 200 <= t <= 204 for t, old, new in modes)
    assert any(old == "inertial" and new == "gnss" and 230 <= t <= 232 for t, old, new in modes)
    q_in = [q for t, m, e, q in errors if 225 < t < 230]
    q_before = [q for t, m, e, q in errors if 190 < t < 200]
    assert not q_in or min(q_before) >= max(q_in)
    assert max(e for t, m, e, q in errors if t > 240) < 5.0


def test_quality_scale():
    assert quality_from_sigma(0.5) == 100
    assert quality_from_sigma(10.0) == 67
    assert quality_from_sigma(1000.0) == 0
    assert quality_from_sigma(float("nan")) == 0
