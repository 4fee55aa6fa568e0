"""Mode transitions of the fusion core driven by scripted validity: GNSS priority,
GNSS lost -> RVS, RVS invalid -> inertial, GNSS back -> GNSS with a counted reset."""
from dataclasses import replace

import numpy as np
import pytest

from kns_service.fusion import FusionConfig, FusionCore
from kns_service.modes import ModeConfig, ModeController
from sim_link.scenario import Outage, load_scenario
from sim_link.stream import SimulatedFlight
from sim_link.trajectory import Segment


def test_mode_controller_transitions_with_reasons():
    m = ModeController(ModeConfig(gnss_timeout_s=3.0, rvs_timeout_s=1.0))
    m.aligned(10.0, "levelled")
    m.gnss_fused(11.0)
    for t in np.arange(11.1, 14.0, 0.1):
        m.rvs_fused(t)
        m.tick(t)
    m.tick(14.5)                          # GNSS quiet > 3 s, RVS fresh -> rvs
    m.tick(16.0)                          # RVS quiet > 1 s -> inertial
    m.rvs_fused(17.0)                     # RVS back, no GNSS -> rvs
    m.gnss_fused(18.0)                    # GNSS back -> gnss
    seq = [(t.old, t.new) for t in m.transitions]
    assert seq == [("align", "inertial"), ("inertial", "gnss"), ("gnss", "rvs"),
                   ("rvs", "inertial"), ("inertial", "rvs"), ("rvs", "gnss")]
    assert "GNSS absent" in m.transitions[2].reason
    assert "RVS absent" in m.transitions[3].reason


def test_inertial_reason_names_what_still_aids_it():
    m = ModeController(ModeConfig(gnss_timeout_s=1.0))
    m.inertial_aid = "rotor-drag aided while airborne"
    m.aligned(0.0, "levelled")
    m.gnss_fused(1.0)
    m.tick(2.5)
    assert m.transitions[-1].new == "inertial"
    assert m.transitions[-1].reason == ("GNSS absent or invalid > 1 s, no RVS; "
                                        "rotor-drag aided while airborne")


@pytest.mark.slow
def test_fusion_core_modes_on_a_simulated_flight():
    scn = load_scenario("paper-rvs")
    segs = (Segment("hold", duration_s=40.0),) + scn.trajectory.segment[:6]
    scn = replace(scn,
                  trajectory=replace(scn.trajectory, segment=segs, duration_s=330.0,
                                     heading_deg=60.0),
                  timeline=replace(scn.timeline, gnss_on_s=0.0, gnss_lost_s=None,
                                   gnss_outage=(Outage(150.0, 100.0),)),
                  rvs=replace(scn.rvs, outages=((200.0, 15.0),)))
    sim = SimulatedFlight(scn, seed=2)
    cfg = FusionConfig(terrain=replace(FusionConfig().terrain,
                                       elevation_m=scn.rvs.terrain_elevation_m))
    core = FusionCore(cfg)
    quality = {}
    for t_s, sample in sim.samples():
        core.push(sample, t_s)
        if sample.source == "sim/imu" and abs(t_s - round(t_s)) < 1e-9 and core.solution():
            quality[round(t_s)] = core.solution().quality
    seq = [(round(t.t_s), t.old, t.new) for t in core.modes.transitions]
    names = [(o, n) for _, o, n in seq]
    assert names[:2] == [("align", "inertial"), ("inertial", "gnss")]
    assert ("gnss", "rvs") in names and ("rvs", "inertial") in names
    assert ("inertial", "rvs") in names and ("rvs", "gnss") in names
    t_of = {(o, n): t for t, o, n in seq}
    assert 150 <= t_of[("gnss", "rvs")] <= 155
    assert 200 <= t_of[("rvs", "inertial")] <= 203
    assert 215 <= t_of[("inertial", "rvs")] <= 217
    assert 250 <= t_of[("rvs", "gnss")] <= 252
    resets_before = core.solution().reset_counter
    # acquisition, heading in motion; GNSS back after the outage is fused through the gate,
    # not reset onto: the Doppler kept the INS consistent meanwhile
    assert resets_before >= 2
    assert quality[212] < quality[199] < quality[140]     # honest covariance growth
