"""Rotor-drag aiding on a simulated multirotor, where the drag law holds by construction.

GIVEN a multirotor truth (sim_link.multirotor): it climbs, flies legs of 5-7 m/s with
turns of the nose, in a constant 3.6 m/s wind; its accelerometer sees the rotor drag
(mu = 0.25 / 0.2 1/s). A MEMS IMU (20 deg/h gyro bias, 3 mg accelerometer bias, 500 ppm
scale factors, 100 arcsec misalignment) logs at 50 Hz, with vibration of 0.3 m/s^2 on the
0.2 s mean of its x/y outputs. A 5 Hz GNSS runs with the paper's error model. KNS gets
the datasheet belief, a compass heading within 2 deg, and a nominal mu of 0.2 / 0.2.
WHEN GNSS is withheld for the last 30 s of a 100 s flight, over 12 seeds,
THEN with the drag model the horizontal error at the end of the outage is a fraction of
the error without it. The position NEES averaged over the seeds is inside its
chi-square 95 % bounds. The velocity is not overconfident. The wind and the drag
coefficients are learnt within their reported sigmas.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.stats import chi2

from drivers.samples import GnssFix, ImuSample
from kns_service.aiding.drag import DragConfig
from kns_service.fusion import AlignmentConfig, FusionConfig, FusionCore
from kns_service.nav.earth import position_error_ned_m
from kns_service.nav.filter import FilterConfig
from sim_link.multirotor import MultirotorTrajectory
from sim_link.sensors.gnss import GnssErrorConfig, GnssErrorModel
from sim_link.sensors.imu import ImuErrorConfig, ImuErrorModel

RATE_HZ, GNSS_HZ = 50.0, 5.0
OUTAGE_S = (70.0, 100.0)
SEEDS = range(12)
MU, WIND_NE = (0.25, 0.2), (2.0, -3.0)
VIBRATION_MPS2 = 0.3                     # 1 sigma of the 0.2 s mean of f_x, f_y
WINDOW_S = 0.2
IMU = ImuErrorConfig(gyro_bias_dph=20.0, gyro_drift_sigma_dph=2.0, gyro_scale_ppm=500.0,
                     gyro_misalign_arcsec=100.0, gyro_arw_dpsh=0.2, accel_bias_mg=3.0,
                     accel_drift_sigma_mg=0.3, accel_scale_ppm=500.0,
                     accel_misalign_arcsec=100.0, accel_vrw_mps_per_sqrth=0.1)
GNSS = GnssErrorConfig(rate_hz=GNSS_HZ, vel_latency_s=0.2)


@pytest.fixture(scope="module")
def flight():
    """The truth and its ideal increments."""
    tr = MultirotorTrajectory(
        lat_deg=55.7, lon_deg=37.6, h_m=150.0, heading_deg=30.0, duration_s=OUTAGE_S[1] + 1.0,
        mu_per_s=MU, wind_ne_mps=WIND_NE,
        velocity_ramps=[(10, 4, 5, 0, -1), (16, 3, 0, 0, 1), (25, 5, -5, 6, 0),
                        (40, 5, 3, -6, 0), (55, 5, -3, 0, 0.5), (62, 4, 0, 0, -0.5),
                        (75, 5, 4, 4, 0), (88, 5, -4, -2, 0)],
        yaw_rate_ramps=[(20, 2, 20), (30, 2, -20), (45, 3, -30), (52, 3, 30), (80, 2, 15),
                        (90, 2, -15)])
    return tr, tr.imu_increments(RATE_HZ, t_end_s=OUTAGE_S[1])


def _fly(flight, seed: int, drag: bool, heading_source: str = "config"):
    """(horizontal error m, position NEES, velocity NEES, the core) at the outage's end;
    the initial heading a compass's (``config``, 2 deg) or from GNSS in motion."""
    tr, (t, dth, dv) = flight
    rng = np.random.default_rng(seed)
    dt = 1.0 / RATE_HZ
    m_dth, m_dv = (x[:, 0] for x in ImuErrorModel(IMU, 1, rng).corrupt(dth, dv, dt))
    vibration_vrw = VIBRATION_MPS2 * np.sqrt(WINDOW_S)              # m/s/sqrt(s)
    m_dv[:, :2] += vibration_vrw * np.sqrt(dt) * rng.standard_normal((len(m_dv), 2))
    t_gnss = np.arange(1, int(OUTAGE_S[0] * GNSS_HZ)) / GNSS_HZ      # withheld from 70 s on
    g = GnssErrorModel(GNSS, 1, rng).measure(tr, t_gnss)
    model = IMU.datasheet_belief(FilterConfig().model)
    model = replace(model, vrw_mps_per_sqrt_s=float(np.hypot(model.vrw_mps_per_sqrt_s,
                                                              vibration_vrw)))
    # the truth's wind is constant: the belief's random walk is kept small
    drag_cfg = DragConfig(enabled=drag, sigma_mps2=VIBRATION_MPS2, wind_psd_m2ps3=1e-4)
    heading_deg = float(np.degrees(tr.state_at(np.array([5.0])).euler_rad[0, 2]))
    cfg = FusionConfig(
        filter=FilterConfig(gnss_vel_latency_s=GNSS.vel_latency_s, model=model, drag=drag_cfg),
        imu_rate_hz=RATE_HZ,
        alignment=AlignmentConfig(static_s=8.0, heading_source=heading_source,
                                  heading_deg=heading_deg + rng.normal(0.0, 2.0),
                                  heading_sigma_deg=2.0, max_rate_dps=5.0,
                                  max_accel_dev_mps2=1.0))
    core = FusionCore(cfg)
    j = 0
    for k in range(len(m_dth)):
        while j < len(t_gnss) and t_gnss[j] <= t[k + 1]:
            core.push(GnssFix(t_device_s=t_gnss[j], t_rx_s=t_gnss[j], source="sim",
                              lat_rad=float(g.lat_rad[j, 0]), lon_rad=float(g.lon_rad[j, 0]),
                              h_m=float(g.h_m[j, 0]), v_ned_mps=tuple(map(float, g.v_n_mps[j, 0])),
                              sigma_h_m=float(g.sigma_h_m[j, 0]), sigma_v_m=float(g.sigma_v_m[j, 0]),
                              sigma_vel_mps=float(g.sigma_vel_mps[j, 0]), fix_type=3,
                              num_sats=12, ready=True, t_valid_s=t_gnss[j]), t_gnss[j])
            j += 1
        core.push(ImuSample(t_device_s=t[k + 1], t_rx_s=t[k + 1], source="sim",
                            dtheta_b_rad=tuple(m_dth[k]), dv_b_mps=tuple(m_dv[k]), dt_s=dt),
                  t[k + 1])
    sol = core.solution()
    st = tr.state_at(np.array([sol.t_s]))
    e = position_error_ned_m(np.array([sol.lat_rad]), np.array([sol.lon_rad]),
                             np.array([sol.h_m]), st.lat_rad, st.lon_rad, st.h_m)[0, :2]
    ev = (np.array(sol.v_n_mps) - st.v_n_mps[0])[:2]
    nees_p = float(e @ np.linalg.solve(sol.cov_pos_ned_m2[:2, :2], e))
    nees_v = float(ev @ np.linalg.solve(sol.cov_vel_ned_m2ps2[:2, :2], ev))
    return float(np.hypot(*e)), nees_p, nees_v, core


@pytest.fixture(scope="module")
def runs(flight):
    return {drag: [_fly(flight, s, drag) for s in SEEDS] for drag in (True, False)}


def test_truth_obeys_the_drag_law(flight):
    tr, _ = flight
    st = tr.state_at(np.linspace(0.0, OUTAGE_S[1], 1001))
    v_rel_b = np.einsum("tji,tj->ti", st.C_nb, st.v_n_mps - np.array([*WIND_NE, 0.0]))
    assert np.abs(st.f_b_mps2[:, :2] + np.array(MU) * v_rel_b[:, :2]).max() < 1e-4
    assert np.abs(st.f_b_mps2[:, :2]).max() > 1.0                      # drag is felt


def test_drag_bounds_the_outage_drift(runs):
    with_drag = np.array([r[0] for r in runs[True]])
    without = np.array([r[0] for r in runs[False]])
    assert with_drag.mean() < 0.4 * without.mean(), (with_drag, without)   # measured 0.26
    assert all(r[3].counters["drag"] > 400 for r in runs[True])             # 5 Hz airborne
    assert all(r[3].counters["drag"] == 0 for r in runs[False])
    # ESTIMATOR_STATUS's velocity ratio comes from the drag updates once GNSS is gone
    assert all(0.0 <= r[3].solution().test_ratios[0] < 1.0 for r in runs[True])
    assert all(np.isnan(r[3].solution().test_ratios[0]) for r in runs[False])


def test_drag_filter_is_consistent(runs):
    n = len(SEEDS)
    nees_p = np.mean([r[1] for r in runs[True]])
    nees_v = np.mean([r[2] for r in runs[True]])
    lo, hi = chi2.ppf([0.025, 0.975], 2 * n) / n
    assert lo < nees_p < hi, (nees_p, lo, hi)                 # measured 1.24
    assert nees_v < hi, nees_v                                # not overconfident


def test_wind_and_drag_coefficients_are_learnt(runs):
    for *_, core in runs[True]:
        f, L = core.filter, core.filter.layout
        for block, truth in (("wind", WIND_NE), ("drag_mu", MU)):
            sigma = np.sqrt(np.diag(f.P[0])[L[block]])
            err = f.est.extra[block][0] - np.array(truth)
            assert (np.abs(err) < 4.0 * sigma).all(), (block, err, sigma)
        assert np.abs(f.est.extra["wind"][0] - WIND_NE).max() < 1.0


def test_heading_from_gnss_in_motion(flight):
    """No compass: the heading comes from GNSS velocity against the INS velocity once the
    copter moves (alignment.heading_source = gnss). Both velocities must be over the
    threshold at that epoch. Before that was required, a fix over it with the INS still
    under it reset the INS velocity to GNSS, and the next epoch "aligned" it against
    itself: 22 deg off with a 0.6 deg sigma on one of these seeds. The sigma now also
    carries the INS velocity's own cross-track uncertainty. At the end of the flight the
    heading is within 2.4 deg on all six seeds."""
    tr, _ = flight
    for seed in range(6):
        *_, core = _fly(flight, seed, True, heading_source="gnss")
        sol = core.solution()
        yaw_true = tr.state_at(np.array([sol.t_s])).euler_rad[0, 2]
        err_deg = np.degrees(np.angle(np.exp(1j * (sol.euler_rad[2] - yaw_true))))
        assert abs(err_deg) < 6.0, (seed, err_deg)               # measured 2.4 at most
        assert core.counters["drag"] > 300                        # after the alignment


def test_heading_reported_unknown_until_aligned(flight):
    """While the heading waits for the alignment in motion, the solution says so: yaw
    variance pi^2 (the filter's own heading state is held at zero meanwhile)."""
    tr, (t, dth, dv) = flight
    core = FusionCore(FusionConfig(
        imu_rate_hz=RATE_HZ, alignment=AlignmentConfig(static_s=8.0, heading_source="gnss",
                                                       max_rate_dps=5.0)))
    st = tr.state_at(np.array([9.0]))
    fix = GnssFix(t_device_s=9.0, t_rx_s=9.0, source="sim", lat_rad=float(st.lat_rad[0]),
                  lon_rad=float(st.lon_rad[0]), h_m=float(st.h_m[0]), v_ned_mps=(0.0, 0.0, 0.0),
                  sigma_h_m=1.0, sigma_v_m=2.0, sigma_vel_mps=0.1, fix_type=3, num_sats=12,
                  ready=True, t_valid_s=9.0)
    core.push(fix, 0.0)                                  # the initial position
    for k in range(int(9.5 * RATE_HZ)):                  # at rest: levelled at 8 s
        core.push(ImuSample(t_device_s=t[k + 1], t_rx_s=t[k + 1], source="sim",
                            dtheta_b_rad=tuple(dth[k]), dv_b_mps=tuple(dv[k]),
                            dt_s=1.0 / RATE_HZ), t[k + 1])
        if k == int(9.0 * RATE_HZ):
            core.push(fix, 9.0)
    sol = core.solution()
    assert sol.mode == "gnss" and core.gnss.heading_pending[0]
    assert sol.cov_att_rad2[2, 2] == pytest.approx(np.pi**2)
    assert sol.cov_att_rad2[0, 0] < 1e-3
