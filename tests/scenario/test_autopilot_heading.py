"""Alignment with the autopilot's attitude: at rest its yaw is the heading (a copter has no
GNSS heading before it moves fast); in motion its whole attitude, with a GNSS fix.

GIVEN the autopilot's attitude (sim_link's AHRS truth model: 0.3 / 1.5 deg biases) at 10 Hz,
and the paper-rvs vehicle on the ground, or the simulated MEMS multirotor flying
WHEN KNS levels with heading_source = "autopilot", or is started in flight
THEN the heading is known at once, within 3 sigma of truth, its sigma the configured one;
the in-motion alignment names its source and holds the vehicle within metres.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from kns_service.fusion import FusionConfig, FusionCore
from kns_service.logreplay import load_fusion_config
from kns_service.nav import earth
from kns_service.nav.attitude import quat_to_euler, wrap_pi
from sim_link.emulator import ground_hold
from sim_link.scenario import load_scenario
from sim_link.sensors import AhrsErrorConfig
from sim_link.stream import SimulatedFlight


def flight(name, seed=3, hold_s=0.0):
    """Scenario ``name`` after ``hold_s`` on the ground (the emulator's hold)."""
    scn = ground_hold(load_scenario(name), hold_s, gnss_on_ground=True)
    return SimulatedFlight(scn, seed=seed, ahrs=AhrsErrorConfig())


def test_levelled_with_the_autopilots_heading():
    sim = flight("paper-rvs", hold_s=35.0)
    base = FusionConfig(terrain=replace(FusionConfig().terrain, elevation_m=100.0))
    cfg = replace(base, alignment=replace(base.alignment, heading_source="autopilot"))
    core = FusionCore(cfg)
    for t_s, s in sim.samples():
        core.push(s, t_s)
        if core.filter is not None:
            break
    tr = core.modes.transitions[0]
    assert "the autopilot's heading" in tr.reason, tr.reason
    assert not core.gnss.heading_pending[0]
    sol = core.solution()
    truth = sim.traj.state_at(np.array([sol.t_s])).euler_rad[0]
    sigma = np.sqrt(sol.cov_att_rad2[2, 2])
    assert sigma == pytest.approx(np.radians(cfg.alignment.autopilot_heading_sigma_deg), rel=0.05)
    assert abs(wrap_pi(sol.euler_rad[2] - truth[2])) < 3 * sigma


def test_started_in_flight_from_the_autopilots_attitude():
    sim = flight("multirotor")
    cfg = load_fusion_config("consumer-mems")
    core = FusionCore(cfg)
    t_start = 25.0                                    # the daemon starts 25 s into the flight
    errors = []
    for t_s, s in sim.samples():
        if t_s < t_start:
            continue
        core.push(s, t_s)
        if core.filter is not None and s.source == "sim/imu" and round(t_s * 100) % 50 == 0:
            sol = core.solution()
            st = sim.traj.state_at(np.array([t_s]))
            e = earth.position_error_ned_m(sol.lat_rad, sol.lon_rad, sol.h_m, st.lat_rad[0],
                                           st.lon_rad[0], st.h_m[0])
            errors.append((t_s, float(np.hypot(e[0], e[1]))))
        if t_s > t_start + 40.0:
            break
    tr = core.modes.transitions[0]
    assert "in motion: the autopilot's attitude" in tr.reason, tr.reason
    assert tr.t_s - t_start < 2.0                     # at once (a fresh fix and attitude)
    t, e = np.array(errors).T
    assert e.max() < 5.0, e.max()
