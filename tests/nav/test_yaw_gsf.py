"""The in-motion alignment's parts (kns_service/aiding/yaw_gsf.py) against sim_link truth.

GIVEN a ground vehicle moving from its first sample (sim_link truth, level body: a turn is
felt as lateral specific force), a consumer MEMS IMU (sim_link truth model) and a 5 Hz
GNSS velocity,
WHEN the tilt filter levels in motion and the bank of yaw hypotheses runs on the GNSS
velocity,
THEN the tilt filter's tilt converges from a wrong start and stays within a degree through
the turns (with the forward-motion model; without it the turns tilt it by several degrees);
the hypotheses' prediction has the Jacobian its covariance uses (finite differences); and
over 12 seeds the yaw estimate converges within 30 s to within its own sigma: the
normalized yaw error at the hand-over has an RMS inside [0.3, 1.5] and none beyond 3.
"""
from __future__ import annotations

import numpy as np
import pytest

from kns_service.aiding.yaw_gsf import TiltFilter, YawGsf, YawGsfConfig, yaw_of
from kns_service.nav.attitude import euler_to_quat, quat_to_dcm, wrap_pi
from sim_link.sensors.gnss import GnssErrorConfig, GnssErrorModel
from sim_link.sensors.imu import ImuErrorConfig, ImuErrorModel
from sim_link.trajectory import Segment, Trajectory

RATE_HZ, GNSS_HZ = 100.0, 5.0
MEMS = ImuErrorConfig(gyro_bias_dph=20.0, gyro_drift_sigma_dph=2.0, gyro_scale_ppm=500.0,
                      gyro_misalign_arcsec=100.0, gyro_arw_dpsh=0.2, accel_bias_mg=3.0,
                      accel_drift_sigma_mg=0.3, accel_scale_ppm=500.0,
                      accel_misalign_arcsec=100.0, accel_vrw_mps_per_sqrth=8.0)
GNSS = GnssErrorConfig(rate_hz=GNSS_HZ, vel_latency_s=0.2)


def ground_vehicle(heading_deg: float = -35.0, duration_s: float = 60.0) -> Trajectory:
    """10 m/s from t = 0; turns of 90, -120 and 180 deg (15 deg 'bank' = 2.6 m/s^2 lateral),
    an acceleration to 15 m/s."""
    segs = (Segment("cruise", duration_s=5.0),
            Segment("turn", bank_deg=15.0, heading_change_deg=90.0, transition_s=2.0),
            Segment("accelerate", duration_s=8.0, to_speed_mps=15.0),
            Segment("turn", bank_deg=10.0, heading_change_deg=-120.0, transition_s=2.0),
            Segment("cruise", duration_s=10.0),
            Segment("turn", bank_deg=15.0, heading_change_deg=180.0, transition_s=2.0))
    return Trajectory(segs, 55.7, 37.6, 150.0, heading_deg, speed_mps=10.0,
                      duration_s=duration_s, ground=True)


def run(traj, seed: int, cfg=YawGsfConfig(), tilt_start=None):
    """The tilt filter and the bank over ``traj``: per GNSS epoch (t_s, tilt error deg,
    yaw error rad, yaw sigma rad, converged)."""
    rng = np.random.default_rng(seed)
    imu, gnss = ImuErrorModel(MEMS, 1, rng), GnssErrorModel(GNSS, 1, rng)
    t_imu = np.arange(int(traj.duration_s * RATE_HZ) + 1) / RATE_HZ
    dth, dv = imu.corrupt(*traj.increments_over(t_imu), 1.0 / RATE_HZ)
    t_gnss = np.arange(1, int(traj.duration_s * GNSS_HZ)) / GNSS_HZ
    gb = gnss.measure(traj, t_gnss)
    g = YawGsf(cfg, TiltFilter(cfg, tilt_start))
    out, j, speed, dspeed = [], 0, None, 0.0
    for k in range(len(t_imu) - 1):
        t = t_imu[k + 1]
        g.push_imu(dth[k, 0], dv[k, 0], 1.0 / RATE_HZ, speed, dspeed)
        if j < len(t_gnss) and t >= t_gnss[j] - 1e-9:
            v = gb.v_n_mps[j, 0]
            new_speed = float(np.linalg.norm(v))
            dspeed = 0.0 if speed is None else (new_speed - speed) * GNSS_HZ
            speed = new_speed
            g.push_velocity(v[:2], float(gb.sigma_vel_mps[j, 0]))
            st = traj.state_at(np.array([t]))
            down_est, down_true = quat_to_dcm(g.tilt.q_nb)[2], st.C_nb[0, 2]
            tilt = np.degrees(np.arccos(np.clip(down_est @ down_true, -1.0, 1.0)))
            psi, sig = g.yaw()
            out.append((t, tilt, float(wrap_pi(psi - st.euler_rad[0, 2])), sig, g.converged()))
            j += 1
    return out


def test_tilt_filter_levels_in_motion_and_through_turns():
    traj = ground_vehicle()
    wrong = euler_to_quat(np.array([np.radians(8.0), np.radians(-6.0), 0.0]))
    rows = run(traj, 1, tilt_start=wrong)
    tilt = np.array([r[1] for r in rows])
    t = np.array([r[0] for r in rows])
    assert tilt[0] > 7.0                                   # the wrong start
    assert tilt[t > 20.0].max() < 1.0                      # levelled, turns included
    off = run(traj, 1, YawGsfConfig(forward_motion=False), tilt_start=wrong)
    assert max(r[1] for r in off if r[0] > 20.0) > 3.0     # the turns tilt it without


def test_prediction_jacobian_against_finite_differences():
    """d(v_k)/d(psi_k) of one prediction step is the F the covariance uses."""
    cfg = YawGsfConfig(models=4)
    q = euler_to_quat(np.array([0.05, -0.03, 0.4]))
    dv_b, dth_b, dt = np.array([0.3, -0.2, -9.8 * 0.01]), np.array([1e-3, -2e-3, 5e-3]), 0.01

    def step(psi_offset):
        g = YawGsf(cfg, TiltFilter(cfg, q))
        g.start(np.array([5.0, -2.0]), 0.3)
        g.x[:, 2] += psi_offset
        P0 = g.P.copy()
        g.push_imu(dth_b, dv_b, dt)
        return g.x.copy(), P0, g.P.copy()

    x0, P0, P1 = step(0.0)
    eps = 1e-6
    xp, _, _ = step(eps)
    xm, _, _ = step(-eps)
    dvdpsi = (xp[:, :2] - xm[:, :2]) / (2 * eps)           # (M, 2)
    F = np.tile(np.eye(3), (4, 1, 1))
    F[:, :2, 2] = dvdpsi
    q_v = cfg.vel_rw_mps_per_sqrt_s ** 2 * dt
    Q = np.diag([q_v, q_v, cfg.yaw_rw_rad_per_sqrt_s ** 2 * dt])
    np.testing.assert_allclose(P1, F @ P0 @ np.swapaxes(F, -1, -2) + Q, rtol=1e-6, atol=1e-12)
    assert np.abs(dvdpsi).max() > 1e-3                      # the coupling is there


@pytest.mark.slow
def test_yaw_converges_within_its_sigma_over_seeds():
    normalized, t_conv = [], []
    for seed in range(12):
        traj = ground_vehicle(heading_deg=30.0 * seed - 170.0)
        rows = run(traj, 100 + seed)
        first = next((r for r in rows if r[4]), None)
        assert first is not None, f"seed {seed}: no hand-over in {traj.duration_s:g} s"
        t_conv.append(first[0])
        normalized.append(first[2] / first[3])
    z = np.array(normalized)
    assert max(t_conv) <= 30.0
    assert np.abs(z).max() < 3.0
    assert 0.3 <= np.sqrt(np.mean(z * z)) <= 1.5


def test_yaw_of_reads_the_heading():
    for yaw in (-3.0, -1.0, 0.0, 0.7, 3.1):
        assert yaw_of(euler_to_quat(np.array([0.2, -0.1, yaw]))) == pytest.approx(yaw)
