"""A fixed-wing's GNSS outage held by the zero-sideslip model (kns_service.aiding.sideslip).

GIVEN a simulated fixed-wing (sim_link truth: coordinated flight, so no sideslip; no wind)
with a consumer MEMS IMU at 50 Hz, aligned at rest with a configured heading, taking off,
circling and flying legs at 20 m/s, and a 60 s GNSS outage from 150 s,
WHEN FusionCore runs with the consumer-mems profile and the scale-factor states (as a
fixed-wing log is replayed), with and without the sideslip model,
THEN with it the horizontal error at the outage's end is less than half of what it is
without, the model learns a wind near the true zero, and the error stays within three of
KNS's own sigmas.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from kns_service.fusion import FusionCore
from kns_service.logreplay import load_fusion_config
from kns_service.nav import earth
from sim_link.scenario import Outage, Scenario, Timeline
from sim_link.stream import SimulatedFlight
from sim_link.trajectory import Segment, Trajectory
from tests.scenario.test_ground_alignment import MEMS, NOISY

HEADING_DEG = 30.0
OUTAGE = Outage(150.0, 60.0)


def fixed_wing() -> Trajectory:
    segs = (Segment("cruise", duration_s=15.0),
            Segment("accelerate", duration_s=10.0, to_speed_mps=20.0),
            Segment("climb", dh_m=60.0, rate_mps=3.0),
            Segment("turn", bank_deg=25.0, heading_change_deg=360.0, transition_s=2.0),
            Segment("cruise", duration_s=20.0),
            Segment("turn", bank_deg=20.0, heading_change_deg=-270.0, transition_s=2.0),
            Segment("cruise", duration_s=15.0),
            Segment("turn", bank_deg=25.0, heading_change_deg=540.0, transition_s=2.0),
            Segment("cruise", duration_s=20.0),
            Segment("turn", bank_deg=20.0, heading_change_deg=-180.0, transition_s=2.0))
    return Trajectory(segs, 55.7, 37.6, 150.0, HEADING_DEG, duration_s=OUTAGE.start_s
                      + OUTAGE.duration_s + 5.0)


def fly(seed: int, sideslip: bool):
    """(horizontal error m, KNS's horizontal sigma m) at the outage's end, the wind (N, E)."""
    scn = Scenario(name="fixed-wing", imu=MEMS, gnss=replace(NOISY, pos_white_2sigma_m=1.0),
                   timeline=Timeline(imu_rate_hz=50.0, gnss_on_s=0.0, gnss_outage=(OUTAGE,)))
    sim = SimulatedFlight(scn, seed=seed, traj=fixed_wing(), rvs=False)
    base = load_fusion_config("consumer-mems")
    fcfg = replace(base.filter, scale_factors=True,
                   sideslip=replace(base.filter.sideslip, enabled=sideslip))
    cfg = replace(base, imu_rate_hz=50.0, filter=fcfg, alignment=replace(
        base.alignment, heading_source="config", heading_deg=HEADING_DEG))
    core = FusionCore(cfg)
    t_end = OUTAGE.start_s + OUTAGE.duration_s - 0.5
    for t_s, s in sim.samples():
        core.push(s, t_s)
        if t_s >= t_end:
            break
    sol = core.solution()
    st = sim.traj.state_at(np.array([t_s]))
    e = earth.position_error_ned_m(sol.lat_rad, sol.lon_rad, sol.h_m, st.lat_rad[0],
                                   st.lon_rad[0], st.h_m[0])
    sigma = float(np.sqrt(sol.cov_pos_ned_m2[0, 0] + sol.cov_pos_ned_m2[1, 1]))
    wind = core.filter.est.extra["wind"][0].copy() if sideslip else None
    return float(np.hypot(e[0], e[1])), sigma, wind, core


@pytest.mark.parametrize("seed", [3, 4])
def test_sideslip_holds_a_fixed_wing_outage(seed):
    err_on, sigma_on, wind, core = fly(seed, sideslip=True)
    err_off, _, _, _ = fly(seed, sideslip=False)
    assert core.counters["sideslip"] > 50
    assert err_on < 0.5 * err_off, (err_on, err_off)
    assert err_on < 3.0 * sigma_on, (err_on, sigma_on)
    assert np.hypot(*wind) < 1.5, wind
