"""Truth sensor error models: statistics over many realizations, latencies, flags.

Every level is checked against SPEC §1.2-1.3 (2 sigma / 3 sigma) with seeded generators;
the tolerances are several standard errors of the estimate, so the tests can fail.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.optimize import curve_fit
from scipy.spatial.transform import Rotation

from kns_service.nav import earth
from sim_link.sensors import (FlatTerrain, GnssErrorConfig, GnssErrorModel, ImuErrorConfig,
                              ImuErrorModel, RvsErrorConfig, RvsErrorModel, epochs)
from sim_link.trajectory import Segment, Trajectory

DPH = np.pi / 180.0 / 3600.0          # deg/h -> rad/s
ARCSEC = np.pi / 180.0 / 3600.0       # arcsec -> rad
ARCMIN = np.pi / 180.0 / 60.0         # arcmin -> rad
MG = 9.80665e-3                       # mg -> m/s^2
REL_TOL = 0.03                        # "within a few per cent"


@pytest.fixture(scope="module")
def traj():
    """Accelerate to 50 m/s, climb 100 m at 5 m/s, 90 deg right turn at 30 deg bank."""
    return Trajectory([Segment("accelerate", duration_s=10, to_speed_mps=50),
                       Segment("climb", dh_m=100.0, rate_mps=5.0),
                       Segment("turn", bank_deg=30, heading_change_deg=90)],
                      lat_deg=56.3, lon_deg=44.0, h_m=500.0, heading_deg=0.0, duration_s=200)


def rng(seed):
    return np.random.default_rng(seed)


def assert_rel(measured, expected, tol=REL_TOL):
    measured, expected = np.asarray(measured), np.asarray(expected)
    assert np.all(np.abs(measured / expected - 1.0) < tol), (measured, expected)


IMU_ZERO = ImuErrorConfig(gyro_bias_dph=0.0, gyro_drift_sigma_dph=0.0, gyro_scale_ppm=0.0,
                          gyro_misalign_arcsec=0.0, gyro_arw_dpsh=0.0, accel_bias_mg=0.0,
                          accel_drift_sigma_mg=0.0, accel_scale_ppm=0.0,
                          accel_misalign_arcsec=0.0, accel_vrw_mps_per_sqrth=0.0)


# ------------------------------------------------------------------------------- IMU
def test_imu_realized_parameters_statistics():
    cfg = ImuErrorConfig()
    m = ImuErrorModel(cfg, 20000, rng(1))
    assert_rel(m.gyro_bias_radps.std(axis=0), cfg.gyro_bias_dph * DPH)
    assert_rel(m.accel_bias_mps2.std(axis=0), cfg.accel_bias_mg * MG)
    assert_rel(m.gyro_scale.std(axis=0), cfg.gyro_scale_ppm * 1e-6)
    assert_rel(m.accel_scale.std(axis=0), cfg.accel_scale_ppm * 1e-6)
    off = ~np.eye(3, dtype=bool)
    assert_rel(m.gyro_misalign_rad[:, off].std(axis=0), cfg.gyro_misalign_arcsec * ARCSEC)
    assert_rel(m.accel_misalign_rad[:, off].std(axis=0), cfg.accel_misalign_arcsec * ARCSEC)
    assert np.all(m.gyro_misalign_rad[:, ~off] == 0.0)
    # the six angles are independent of each other and of the scale factors
    c = np.corrcoef(np.column_stack([m.gyro_misalign_rad[:, off], m.gyro_scale]).T)
    assert np.max(np.abs(c - np.eye(9))) < 0.03
    expected = np.eye(3) + m.gyro_misalign_rad + m.gyro_scale[:, :, None] * np.eye(3)
    np.testing.assert_allclose(m.gyro_matrix, expected, rtol=0, atol=1e-15)
    # the seeded generator is the only source of randomness
    np.testing.assert_array_equal(m.gyro_matrix, ImuErrorModel(cfg, 20000, rng(1)).gyro_matrix)
    assert not np.array_equal(m.gyro_matrix, ImuErrorModel(cfg, 20000, rng(2)).gyro_matrix)


def test_imu_corrupt_applies_matrix_and_bias(traj):
    cfg = dataclasses.replace(ImuErrorConfig(), gyro_drift_sigma_dph=0.0, gyro_arw_dpsh=0.0,
                              accel_drift_sigma_mg=0.0, accel_vrw_mps_per_sqrth=0.0,
                              gyro_scale_ppm=3000.0, accel_misalign_arcsec=600.0)
    _, dth, dv = traj.imu_increments(100.0, t_end_s=60.0)
    dt = 0.01
    m = ImuErrorModel(cfg, 50, rng(2))
    g, a = m.corrupt(dth, dv, dt)
    assert g.shape == a.shape == (dth.shape[0], 50, 3)
    g_exp = np.einsum("bij,kj->kbi", m.gyro_matrix, dth) + m.gyro_bias_radps * dt
    a_exp = np.einsum("bij,kj->kbi", m.accel_matrix, dv) + m.accel_bias_mps2 * dt
    np.testing.assert_allclose(g, g_exp, rtol=0, atol=1e-15)
    np.testing.assert_allclose(a, a_exp, rtol=0, atol=1e-13)
    # the errors are visible: not the truth
    assert np.max(np.abs(g - dth[:, None])) > 1e-6
    # per-realization truth (K, B, 3) gives the same answer as the shared truth (K, 3)
    g2, _ = ImuErrorModel(cfg, 50, rng(2)).corrupt(np.broadcast_to(dth[:, None], g.shape),
                                                   dv, dt)
    np.testing.assert_allclose(g2, g, rtol=0, atol=1e-17)


def test_imu_white_noise_is_arw_vrw_times_sqrt_dt():
    cfg = dataclasses.replace(IMU_ZERO, gyro_arw_dpsh=0.005, accel_vrw_mps_per_sqrth=0.03)
    dt, k, b = 0.01, 400, 2000
    m = ImuErrorModel(cfg, b, rng(3))
    g, a = m.corrupt(np.zeros((k, 3)), np.zeros((k, 3)), dt)
    arw = cfg.gyro_arw_dpsh * np.pi / 180.0 / 60.0         # rad/sqrt(s)
    vrw = cfg.accel_vrw_mps_per_sqrth / 60.0                # m/s/sqrt(s)
    assert_rel(g.std(axis=(0, 1)), arw * np.sqrt(dt), 0.01)
    assert_rel(a.std(axis=(0, 1)), vrw * np.sqrt(dt), 0.01)
    # white: no correlation between consecutive increments
    assert abs(np.mean(g[1:] * g[:-1]) / np.mean(g * g)) < 0.01
    # integrated: an angle random walk, std of the summed angle = ARW sqrt(t)
    assert_rel(g.sum(axis=0).std(axis=0), arw * np.sqrt(k * dt), 0.05)


def test_imu_gauss_markov_drift_statistics_across_chunks():
    tau, sigma_dph, dt, b = 100.0, 0.02, 1.0, 4000
    cfg = dataclasses.replace(IMU_ZERO, gyro_drift_sigma_dph=sigma_dph, gyro_drift_tau_s=tau)
    m = ImuErrorModel(cfg, b, rng(4))
    zeros = np.zeros((300, 3))
    d1 = m.corrupt(zeros, zeros, dt)[0] / dt        # drift held over each interval, rad/s
    np.testing.assert_array_equal(m.gyro_total_bias_radps, d1[-1])
    d2 = m.corrupt(zeros, zeros, dt)[0] / dt
    d = np.concatenate([d1, d2])                    # (600, B, 3), one chunk boundary at 300
    sigma = sigma_dph * DPH
    assert_rel(d[0].std(), sigma)                   # stationary from the start
    assert_rel(d[-1].std(), sigma)
    for lag in (1, 50, 100):                        # correlation across the chunk boundary
        rho = np.mean(d[250] * d[250 + lag]) / np.mean(d[250] ** 2)
        assert abs(rho - np.exp(-lag * dt / tau)) < 0.03, (lag, rho)


def test_imu_random_walk_drift_grows_with_sqrt_time():
    q = 0.01          # mg/sqrt(h)
    cfg = dataclasses.replace(IMU_ZERO, accel_drift_rw_mg_per_sqrth=q)
    dt, b = 1.0, 4000
    m = ImuErrorModel(cfg, b, rng(5))
    zeros = np.zeros((900, 3))
    for _ in range(2):
        _, a = m.corrupt(zeros, zeros, dt)
    drift = a[-1] / dt
    assert_rel(drift.std(), q * MG / 60.0 * np.sqrt(1800.0))


def test_imu_quantization_residual_bounded_across_chunks():
    lsb_rad, lsb_mps = 5e-6, 1e-4
    cfg = dataclasses.replace(ImuErrorConfig(), gyro_lsb_rad=lsb_rad, accel_lsb_mps=lsb_mps)
    cfg_free = dataclasses.replace(cfg, gyro_lsb_rad=0.0, accel_lsb_mps=0.0)
    b, dt = 200, 0.01
    quant, free = ImuErrorModel(cfg, b, rng(6)), ImuErrorModel(cfg_free, b, rng(6))
    r = rng(60)
    gq, gf, aq, af = [], [], [], []
    for _ in range(3):
        dth = 1e-3 * r.standard_normal((500, 3))
        dv = 0.098 + 1e-3 * r.standard_normal((500, 3))
        g1, a1 = quant.corrupt(dth, dv, dt)
        g2, a2 = free.corrupt(dth, dv, dt)
        gq.append(g1), gf.append(g2), aq.append(a1), af.append(a2)
    gq, gf, aq, af = map(np.concatenate, (gq, gf, aq, af))
    # outputs are whole numbers of LSB
    np.testing.assert_allclose(gq / lsb_rad, np.round(gq / lsb_rad), atol=1e-6)
    np.testing.assert_allclose(aq / lsb_mps, np.round(aq / lsb_mps), atol=1e-6)
    # the summed quantization error never exceeds half an LSB (residual carried)
    eg = np.cumsum(gf - gq, axis=0)
    ea = np.cumsum(af - aq, axis=0)
    assert np.max(np.abs(eg)) <= 0.5 * lsb_rad * (1 + 1e-6)
    assert np.max(np.abs(ea)) <= 0.5 * lsb_mps * (1 + 1e-6)
    np.testing.assert_allclose(quant.gyro.quantization_residual, eg[-1], atol=1e-12)
    # and it is not trivially zero: a single step errs by up to an LSB
    assert np.max(np.abs(gf - gq)) > 0.5 * lsb_rad


# ------------------------------------------------------------------------------ GNSS
GNSS_ZERO = GnssErrorConfig(pos_sys_h_2sigma_m=0.0, pos_sys_v_2sigma_m=0.0,
                            pos_rand_2sigma_m=0.0, vel_sys_2sigma_mps=0.0,
                            vel_white_2sigma_mps=0.0, sigma_report_variation=0.0)


def test_epochs():
    np.testing.assert_allclose(epochs(0.0, 10.0, 1.0), np.arange(11.0))
    assert epochs(0.0, 1.0, 10.0).size == 11
    assert epochs(5.0, 5.95, 10.0).size == 10
    np.testing.assert_allclose(np.diff(epochs(3.0, 1203.0, 10.0)), 0.1, atol=1e-9)


def test_gnss_two_sigma_levels(traj):
    cfg = GnssErrorConfig()
    b = 20000
    m = GnssErrorModel(cfg, b, rng(10))
    t = epochs(0.0, 100.0, 0.1)                                     # every 10 s
    out = m.measure(traj, t)
    assert out.lat_rad.shape == out.valid.shape == (t.size, b)
    assert out.v_n_mps.shape == out.pos_err_ned_m.shape == (t.size, b, 3)
    sys = out.pos_err_ned_m - out.pos_rand_ned_m
    np.testing.assert_allclose(sys, np.broadcast_to(sys[0], sys.shape), atol=1e-12)
    assert_rel(2.0 * sys[0].std(axis=0), [2.0, 2.0, 12.0])          # systematic, 2 sigma
    assert_rel(2.0 * out.pos_rand_ned_m[[0, -1]].std(axis=(0, 1)), 1.0)   # random, 2 sigma
    assert np.all(np.abs(out.pos_rand_ned_m.mean(axis=1)) < 0.02)
    # the positions carry exactly the stated NED errors
    st = traj.state_at(t)
    err = earth.position_error_ned_m(out.lat_rad, out.lon_rad, out.h_m, st.lat_rad[:, None],
                                     st.lon_rad[:, None], st.h_m[:, None])
    np.testing.assert_allclose(err, out.pos_err_ned_m, atol=1e-6)
    # velocity: systematic 0.05 and white 0.03 (2 sigma, per axis)
    vsys = out.vel_err_n_mps - out.vel_white_n_mps
    np.testing.assert_allclose(vsys, np.broadcast_to(vsys[0], vsys.shape), atol=1e-15)
    assert_rel(2.0 * vsys[0].std(axis=0), 0.05)
    assert_rel(2.0 * out.vel_white_n_mps[:2].std(axis=(0, 1)), 0.03)
    w = out.vel_white_n_mps
    assert abs(np.mean(w[1:] * w[:-1]) / np.mean(w * w)) < 0.01   # white between epochs
    v_true = traj.state_at(t - cfg.vel_latency_s).v_n_mps
    np.testing.assert_allclose(out.v_n_mps - v_true[:, None], out.vel_err_n_mps, atol=1e-12)


def test_gnss_shaping_filter_correlation_time(traj):
    cfg = GnssErrorConfig()
    b = 200
    m = GnssErrorModel(cfg, b, rng(11))
    # two calls: the filter state must carry over between them
    x = np.concatenate([m.measure(traj, epochs(0.0, 1499.0, 1.0)).pos_rand_ned_m,
                        m.measure(traj, epochs(1500.0, 3999.0, 1.0)).pos_rand_ned_m])
    x = x.reshape(x.shape[0], -1)                 # (J, B*3) series of 1 s samples
    lags = np.arange(0, 121)
    n = x.shape[0]
    acf = np.array([np.mean(x[: n - k] * x[k:]) for k in lags])   # known zero mean
    model = lambda tau, s2, beta: s2 * np.exp(-beta * tau) * (1.0 + beta * tau)
    (s2, beta), _ = curve_fit(model, lags, acf, p0=(0.2, 0.05))
    assert abs(1.0 / beta / 30.0 - 1.0) < 0.05, 1.0 / beta       # SPEC: about 30 s
    assert abs(np.sqrt(s2) / 0.5 - 1.0) < 0.05
    rho = acf / acf[0]
    # second order, not first: at 10 s rho = (1 + 1/3) e^-1/3 = 0.955 (first order: 0.717)
    assert abs(rho[10] - (1.0 + 1.0 / 3.0) * np.exp(-1.0 / 3.0)) < 0.005
    # and smooth: the one-second increments are small compared with the process
    assert np.std(np.diff(x, axis=0)) < 0.05 * np.std(x)


def test_gnss_velocity_latency_exact_and_no_position_latency(traj):
    m = GnssErrorModel(GNSS_ZERO, 3, rng(12))
    t = epochs(0.5, 60.0, 1.0)
    out = m.measure(traj, t)
    late, now = traj.state_at(t - 1.1), traj.state_at(t)
    np.testing.assert_allclose(out.v_n_mps, np.broadcast_to(late.v_n_mps[:, None], (t.size, 3, 3)),
                               rtol=0, atol=1e-9)
    assert np.max(np.abs(out.v_n_mps[:, 0] - now.v_n_mps)) > 1.0     # the latency is visible
    np.testing.assert_allclose(out.lat_rad, np.broadcast_to(now.lat_rad[:, None], (t.size, 3)),
                               rtol=0, atol=1e-14)
    np.testing.assert_allclose(out.lon_rad, np.broadcast_to(now.lon_rad[:, None], (t.size, 3)),
                               rtol=0, atol=1e-14)
    np.testing.assert_allclose(out.h_m, np.broadcast_to(now.h_m[:, None], (t.size, 3)),
                               rtol=0, atol=1e-9)
    assert np.max(np.abs(now.h_m - late.h_m)) > 1.0                 # a latency would show


def test_gnss_ready_valid_outages_and_dropouts(traj):
    cfg = dataclasses.replace(GnssErrorConfig(), time_to_first_fix_s=5.0,
                              outages=((20.0, 10.0), (50.0, 3.0)))
    t = epochs(0.0, 80.0, 1.0)
    out = GnssErrorModel(cfg, 4, rng(13)).measure(traj, t)
    ready = t >= 5.0
    outage = ((t >= 20.0) & (t < 30.0)) | ((t >= 50.0) & (t < 53.0))
    np.testing.assert_array_equal(out.ready, np.broadcast_to(ready[:, None], (t.size, 4)))
    np.testing.assert_array_equal(out.valid,
                                  np.broadcast_to((ready & ~outage)[:, None], (t.size, 4)))
    cfg = dataclasses.replace(GnssErrorConfig(), dropout_prob=0.1)
    out = GnssErrorModel(cfg, 2000, rng(14)).measure(traj, t)
    assert abs(1.0 - out.valid.mean() - 0.1) < 0.01
    with pytest.raises(ValueError):
        GnssErrorModel(GnssErrorConfig(), 2, rng(15)).measure(traj, [10.0, 9.0])


def test_gnss_reported_sigma_matches_true_error(traj):
    cfg = GnssErrorConfig()
    out = GnssErrorModel(cfg, 20000, rng(16)).measure(traj, epochs(0.0, 50.0, 0.1))
    rms = np.sqrt(np.mean(out.pos_err_ned_m[0] ** 2, axis=0))     # true RMS per axis
    assert_rel(np.median(out.sigma_h_m), rms[:2], 0.04)
    assert_rel(np.median(out.sigma_v_m), rms[2], 0.04)
    vrms = np.sqrt(np.mean(out.vel_err_n_mps ** 2))
    assert_rel(np.median(out.sigma_vel_mps), vrms, 0.04)
    rel = np.std(np.log(out.sigma_h_m))                            # a small per-epoch scatter
    assert abs(rel - cfg.sigma_report_variation) < 0.005
    assert np.all(out.sigma_h_m > 0.0)


# ------------------------------------------------------------------------------- RVS
RVS_ZERO = RvsErrorConfig(height_3sigma_const_m=0.0, height_3sigma_per_h=0.0,
                          vel_3sigma_const_mps=0.0, vel_3sigma_per_v=0.0,
                          gamma_sigma_arcmin=0.0)


def body_velocity(st):
    return np.einsum("kji,kj->ki", st.C_nb, st.v_n_mps)     # C_bn v_n


@pytest.mark.parametrize("elevation_m", [0.0, 300.0, 490.0])
def test_rvs_height_three_sigma_vs_height(traj, elevation_m):
    cfg = dataclasses.replace(RvsErrorConfig(), terrain_elevation_m=elevation_m)
    t = np.array([5.0, 20.0, 100.0])              # before, during and after the climb
    out = RvsErrorModel(cfg, 20000, rng(20)).measure(traj, t)
    h_true = traj.state_at(t - 0.0035).h_m - elevation_m
    np.testing.assert_allclose(out.height_true_m, h_true, atol=1e-9)
    three_sigma = 3.0 * (out.height_m - h_true[:, None]).std(axis=1)
    assert_rel(three_sigma, 0.7 + 0.03 * h_true)
    assert np.all(np.abs((out.height_m - h_true[:, None]).mean(axis=1))
                  < 0.03 * (0.7 + 0.03 * h_true))


def test_rvs_velocity_three_sigma_vs_speed(traj):
    t = np.array([0.4, 5.4, 100.0])               # truth at 0, 5 and 99.6 s: 0, 25, 50 m/s
    out = RvsErrorModel(RvsErrorConfig(), 20000, rng(21)).measure(traj, t)
    speed = np.linalg.norm(traj.state_at(t - 0.4).v_n_mps, axis=-1)
    assert speed[0] < 1e-9 and abs(speed[1] - 25.0) < 1.0 and abs(speed[2] - 50.0) < 1e-6
    err = np.stack([out.vx_a_mps, out.vz_a_mps], axis=-1) - out.v_a_true_mps[..., :2]
    three_sigma = 3.0 * err.std(axis=1)           # (J, 2)
    assert_rel(three_sigma, (0.5 + 0.005 * speed)[:, None])


def test_rvs_latencies_exact(traj):
    cfg = dataclasses.replace(RVS_ZERO, terrain_elevation_m=100.0)
    t = epochs(0.5, 60.0, 10.0)
    out = RvsErrorModel(cfg, 2, rng(22)).measure(traj, t)
    late_h, late_v, now = traj.state_at(t - 0.0035), traj.state_at(t - 0.4), traj.state_at(t)
    np.testing.assert_allclose(out.height_m, np.broadcast_to((late_h.h_m - 100.0)[:, None],
                                                             (t.size, 2)), rtol=0, atol=1e-9)
    v_b = body_velocity(late_v)
    np.testing.assert_allclose(out.vx_a_mps, np.broadcast_to(v_b[:, :1], (t.size, 2)),
                               rtol=0, atol=1e-9)
    np.testing.assert_allclose(out.vz_a_mps, np.broadcast_to(v_b[:, 1:2], (t.size, 2)),
                               rtol=0, atol=1e-9)
    # the latencies are visible: climbing at 5 m/s moves 17.5 mm in 3.5 ms
    assert np.max(np.abs(out.height_m[:, 0] - (now.h_m - 100.0))) > 0.015
    assert np.max(np.abs(out.vx_a_mps[:, 0] - body_velocity(now)[:, 0])) > 1.0


def test_rvs_gamma_misalignment_applied(traj):
    gamma_arcmin = (20.0, -30.0, 45.0)
    cfg = dataclasses.replace(RVS_ZERO, gamma_mean_arcmin=gamma_arcmin)
    t = epochs(0.0, 100.0, 2.0)
    m = RvsErrorModel(cfg, 3, rng(23))
    out = m.measure(traj, t)
    gamma = np.array(gamma_arcmin) * ARCMIN
    np.testing.assert_allclose(m.gamma_a_rad, np.broadcast_to(gamma, (3, 3)), atol=1e-15)
    C_ab = Rotation.from_rotvec(-gamma).as_matrix()        # independent oracle
    v_a = body_velocity(traj.state_at(t - 0.4)) @ C_ab.T
    np.testing.assert_allclose(out.vx_a_mps, np.broadcast_to(v_a[:, :1], (t.size, 3)),
                               rtol=0, atol=1e-9)
    np.testing.assert_allclose(out.vz_a_mps, np.broadcast_to(v_a[:, 1:2], (t.size, 3)),
                               rtol=0, atol=1e-9)
    # sign of the convention: v_a ~ v_b - gamma x v_b; at 50 m/s forward, the right
    # channel reads -gamma_z V = -0.65 m/s
    i = np.searchsorted(t, 100.0)
    v_b = body_velocity(traj.state_at(t[i:i + 1] - 0.4))[0]
    np.testing.assert_allclose(out.vz_a_mps[i, 0], v_b[1] - gamma[2] * v_b[0] + gamma[0] * v_b[2],
                               atol=2e-4 * 50.0)
    assert out.vz_a_mps[i, 0] < -0.5


def test_rvs_gamma_drawn_per_realization():
    cfg = RvsErrorConfig()
    m = RvsErrorModel(cfg, 20000, rng(24))
    assert_rel(m.gamma_a_rad.std(axis=0), cfg.gamma_sigma_arcmin * ARCMIN)
    assert np.all(np.abs(m.gamma_a_rad.mean(axis=0)) < 0.03 * cfg.gamma_sigma_arcmin * ARCMIN)
    np.testing.assert_allclose(m.C_ab @ np.swapaxes(m.C_ab, -1, -2),
                               np.broadcast_to(np.eye(3), (20000, 3, 3)), atol=1e-14)


def test_rvs_scale_factor(traj):
    cfg = dataclasses.replace(RVS_ZERO, vel_scale_sigma_ppm=2000.0)
    m = RvsErrorModel(cfg, 20000, rng(25))
    assert_rel(m.vel_scale.std(), 2e-3)
    out = m.measure(traj, [100.0])
    np.testing.assert_allclose(out.vx_a_mps, (1.0 + m.vel_scale) * out.v_a_true_mps[..., 0],
                               atol=1e-12)


def test_rvs_validity_range_and_outages(traj):
    t = epochs(0.0, 100.0, 10.0)
    h = traj.state_at(t - 0.0035).h_m                           # 500 .. 600 m
    base = dataclasses.replace(RvsErrorConfig(), outages=((30.0, 5.0),))
    out = RvsErrorModel(dataclasses.replace(base, height_max_m=550.0), 2, rng(26)).measure(traj, t)
    outage = (t >= 30.0) & (t < 35.0)
    expected = (h <= 550.0) & ~outage
    assert expected.any() and (~expected).any()
    np.testing.assert_array_equal(out.valid, np.broadcast_to(expected[:, None], (t.size, 2)))
    out = RvsErrorModel(dataclasses.replace(base, terrain_elevation_m=-3000.0), 2,
                        rng(27)).measure(traj, t)
    assert not out.valid.any()                                   # above 3000 m
    out = RvsErrorModel(dataclasses.replace(base, height_min_m=520.0), 2, rng(28)).measure(traj, t)
    np.testing.assert_array_equal(out.valid[:, 0], (h >= 520.0) & ~outage)
    assert not out.valid[t < 8.0].any()


def test_rvs_terrain_object(traj):
    class Slope:
        def elevation_m(self, lat_rad, lon_rad):
            return 1e5 * (np.asarray(lat_rad) - np.radians(56.3))   # about 16 m per km north

    t = epochs(0.0, 200.0, 1.0)
    out = RvsErrorModel(RVS_ZERO, 1, rng(29), terrain=Slope()).measure(traj, t)
    st = traj.state_at(t - 0.0035)
    np.testing.assert_allclose(out.height_m[:, 0], st.h_m - Slope().elevation_m(st.lat_rad, 0.0),
                               atol=1e-9)
    assert np.ptp(st.h_m - out.height_m[:, 0]) > 20.0              # the terrain is not flat
    assert FlatTerrain(12.0).elevation_m(np.zeros(4), np.zeros(4)).tolist() == [12.0] * 4


def test_datasheet_belief_converts_units_and_separates_drift():
    """The bench tells the filter the scenario's IMU datasheet: deg/h, deg/sqrt(h), mg, ppm
    to SI; the turn-on bias and the drift together as the initial uncertainty, the drift
    alone as the process noise."""
    import math

    from kns_service.nav.error_model import ErrorModelConfig, noise_psd
    from kns_service.nav.state_layout import StateLayout
    from sim_link.sensors import ImuErrorConfig
    imu = ImuErrorConfig(gyro_bias_dph=0.05, gyro_drift_sigma_dph=0.01, gyro_drift_tau_s=600.0,
                         gyro_arw_dpsh=0.005, accel_bias_mg=0.2, accel_drift_sigma_mg=0.05,
                         accel_drift_tau_s=600.0, accel_vrw_mps_per_sqrth=0.03)
    m = imu.datasheet_belief(ErrorModelConfig())
    assert math.isclose(m.arw_rad_per_sqrt_s, math.radians(0.005) / 60.0)
    assert math.isclose(m.vrw_mps_per_sqrt_s, 0.03 / 60.0)
    assert math.isclose(m.gyro_bias_sigma_radps, math.radians(math.hypot(0.05, 0.01)) / 3600.0)
    assert math.isclose(m.accel_bias_drift_sigma_mps2, 0.05e-3 * 9.80665)
    q = noise_psd(StateLayout(("dr", "dv", "psi", "bg", "ba")), m)
    assert math.isclose(q[12], 2.0 * (0.05e-3 * 9.80665) ** 2 / 600.0)   # drift, not turn-on
    assert m.gnss_vel_sys_sigma_mps == ErrorModelConfig().gnss_vel_sys_sigma_mps
    # misalignment 20" and scale 50 ppm spread over one 20 s manoeuvre
    assert math.isclose(m.gyro_rate_psd_s, math.radians(20.0 / 3600.0) ** 2 * 20.0)
    assert math.isclose(m.gyro_scale_rate_psd_s, 50e-6 ** 2 * 20.0)
    assert math.isclose(m.gyro_misalign_sigma_rad, math.radians(20.0 / 3600.0))
    # a constant turn-on bias under the drift: the bias states do not decay
    from kns_service.nav.error_model import continuous_F
    L = StateLayout(("dr", "dv", "psi", "bg", "ba"))
    F = continuous_F(L, m, np.eye(3)[None], np.array([[0.0, 0.0, -9.8]]), np.zeros((1, 3)),
                     np.array([1.0]), np.array([100.0]), np.array([[50.0, 0.0, 0.0]]))
    assert np.all(F[0, 9:15, 9:15] == 0.0)
    F0 = continuous_F(L, ErrorModelConfig(), np.eye(3)[None], np.array([[0.0, 0.0, -9.8]]),
                      np.zeros((1, 3)), np.array([1.0]), np.array([100.0]),
                      np.array([[50.0, 0.0, 0.0]]))
    assert np.allclose(np.diagonal(F0[0])[9:15], -1.0 / 3600.0)
