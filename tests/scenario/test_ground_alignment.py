"""A ground vehicle moving from its first sample: in-motion alignment and receiver accuracy.

GIVEN a ground vehicle already at 10 m/s at its first sample (sim_link truth, level body,
turns of 90, -120 and 180 deg, an acceleration), a consumer MEMS IMU at 100 Hz (sim_link
truth model), no compass and no autopilot attitude, and a 5 Hz receiver whose position
carries 5 m (1 sigma) of white noise per axis and which reports that accuracy
(GnssFix.sigma_h_m, sigma_v_m ~ 5 m; a small systematic offset, 0.25 m 1 sigma),
WHEN FusionCore runs with the consumer-mems profile, heading from GNSS (the yaw estimator)
THEN it is levelled and has its heading within 30 s of the first sample, the heading
within 3 of its own sigmas of truth, and from 30 s after alignment to the end its
horizontal position stays within 1 m rms of truth; with the receiver's accuracy ignored
(the profile's 0.3 m as R) the same run is worse (the gate rejects fixes).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from drivers.samples import GnssFix
from kns_service.fusion import FusionCore
from kns_service.logreplay import load_fusion_config
from kns_service.nav import earth
from kns_service.nav.attitude import wrap_pi
from sim_link.scenario import Scenario, Timeline
from sim_link.sensors.gnss import GnssErrorConfig
from sim_link.sensors.imu import ImuErrorConfig
from sim_link.stream import SimulatedFlight
from sim_link.trajectory import Segment, Trajectory

MEMS = ImuErrorConfig(gyro_bias_dph=20.0, gyro_drift_sigma_dph=2.0, gyro_scale_ppm=500.0,
                      gyro_misalign_arcsec=100.0, gyro_arw_dpsh=0.2, accel_bias_mg=3.0,
                      accel_drift_sigma_mg=0.3, accel_scale_ppm=500.0,
                      accel_misalign_arcsec=100.0, accel_vrw_mps_per_sqrth=8.0)
NOISY = GnssErrorConfig(rate_hz=5.0, vel_latency_s=0.2, pos_latency_s=0.0,
                        pos_sys_h_2sigma_m=0.5, pos_sys_v_2sigma_m=0.5, pos_rand_2sigma_m=0.2,
                        pos_white_2sigma_m=10.0, time_to_first_fix_s=0.0)
DURATION_S = 150.0


def ground_vehicle(heading_deg: float) -> Trajectory:
    segs = (Segment("cruise", duration_s=5.0),
            Segment("turn", bank_deg=15.0, heading_change_deg=90.0, transition_s=2.0),
            Segment("accelerate", duration_s=8.0, to_speed_mps=15.0),
            Segment("turn", bank_deg=10.0, heading_change_deg=-120.0, transition_s=2.0),
            Segment("cruise", duration_s=10.0),
            Segment("turn", bank_deg=15.0, heading_change_deg=180.0, transition_s=2.0),
            Segment("cruise", duration_s=20.0),
            Segment("turn", bank_deg=10.0, heading_change_deg=-90.0, transition_s=2.0))
    return Trajectory(segs, 55.7, 37.6, 150.0, heading_deg, speed_mps=10.0,
                      duration_s=DURATION_S, ground=True)


def drive(seed: int, heading_deg: float, report_accuracy: bool = True):
    """(core, time of the heading hand-over s, heading error rad and sigma rad there,
    per 0.5 s (t_s, horizontal error m))."""
    scn = Scenario(name="ground", timeline=Timeline(imu_rate_hz=100.0, gnss_on_s=0.0),
                   imu=MEMS, gnss=NOISY)
    sim = SimulatedFlight(scn, seed=seed, traj=ground_vehicle(heading_deg), rvs=False)
    base = load_fusion_config("consumer-mems")
    cfg = replace(base, alignment=replace(base.alignment, heading_source="gnss"))
    core = FusionCore(cfg)
    t_head, head, errors = None, None, []
    for t_s, s in sim.samples():
        if isinstance(s, GnssFix) and not report_accuracy:
            s = replace(s, sigma_h_m=None, sigma_v_m=None, sigma_vel_mps=None)
        core.push(s, t_s)
        if core.filter is None or isinstance(s, GnssFix):
            continue
        st = sim.traj.state_at(np.array([t_s]))
        if t_head is None and not core.gnss.heading_pending[0]:
            sol = core.solution()
            t_head = t_s
            head = (float(wrap_pi(sol.euler_rad[2] - st.euler_rad[0, 2])),
                    float(np.sqrt(sol.cov_att_rad2[2, 2])))
        if t_head is not None and round(t_s * 100) % 50 == 0:
            sol = core.solution()
            e = earth.position_error_ned_m(sol.lat_rad, sol.lon_rad, sol.h_m, st.lat_rad[0],
                                           st.lon_rad[0], st.h_m[0])
            errors.append((t_s, float(np.hypot(e[0], e[1]))))
    return core, t_head, head, np.array(errors)


@pytest.mark.parametrize("seed,heading_deg", [(1, -35.0), (2, 120.0)])
def test_ground_vehicle_aligns_in_motion_and_holds_a_metre(seed, heading_deg):
    core, t_head, (d_psi, sigma), err = drive(seed, heading_deg)
    assert t_head is not None and t_head <= 30.0, t_head
    assert abs(d_psi) < 3.0 * sigma, (np.degrees(d_psi), np.degrees(sigma))
    assert "yaw estimator" in [h["source"] for h in core.headings]
    late = err[err[:, 0] >= t_head + 30.0, 1]
    rms = float(np.sqrt(np.mean(late ** 2)))
    assert rms < 1.0, rms
    assert core.counters["realignments"] == 0


def test_ignoring_the_receivers_accuracy_is_worse():
    _, _, _, err = drive(1, -35.0)
    _, t_head, _, err_ignored = drive(1, -35.0, report_accuracy=False)
    rms = lambda e: float(np.sqrt(np.mean(e[e[:, 0] >= 60.0, 1] ** 2)))
    assert rms(err) < 0.5 * rms(err_ignored), (rms(err), rms(err_ignored))
