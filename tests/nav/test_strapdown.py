"""Strapdown mechanization: exact truth, the Schuler period, coning, batches."""
import numpy as np
import pytest

from kns_service.nav import earth
from kns_service.nav.attitude import (attitude_error_psi, euler_to_dcm, euler_to_quat,
                                      quat_conj, quat_mul, quat_normalize, quat_to_dcm,
                                      quat_to_rotvec, rotvec_to_quat)
from kns_service.nav.strapdown import (NavState, RateIntegrator, Strapdown, body_rotation_vector,
                                       increments_from_rates)


def _initial_state(truth, i=0):
    return NavState(truth.lat_rad[i], truth.lon_rad[i], truth.h_m[i], truth.v_n_mps[i],
                    truth.q_nb[i])


@pytest.mark.slow
def test_ideal_increments_reproduce_paper_gnss_truth(paper_gnss_trajectory):
    """GIVEN the whole paper-gnss flight (1300 s) at 100 Hz, WHEN the ideal increments are
    mechanized, THEN the solution follows truth (reached: 0.17 m, 3e-4 m/s, 3e-4 arcsec)."""
    tr = paper_gnss_trajectory
    t, dth, dv = tr.imu_increments(100.0)
    assert t[-1] >= 1200.0
    truth = tr.state_at(t)
    sd = Strapdown(_initial_state(truth))
    pos_max = vel_max = att_max = 0.0
    for k in range(len(dth)):
        s = sd.step(dth[k], dv[k], 0.01)
        if (k + 1) % 50 == 0:
            i = k + 1
            pos_max = max(pos_max, np.linalg.norm(earth.position_error_ned_m(
                s.lat_rad, s.lon_rad, s.h_m, truth.lat_rad[i], truth.lon_rad[i], truth.h_m[i])))
            vel_max = max(vel_max, np.linalg.norm(s.v_n_mps - truth.v_n_mps[i]))
            att_max = max(att_max, np.linalg.norm(attitude_error_psi(s.C_nb, truth.C_nb[i])))
    assert pos_max < 1.0
    assert vel_max < 0.01
    assert np.degrees(att_max) * 3600 < 5.0


def test_schuler_period_with_accelerometer_bias():
    """Stationary, vertical channel held by an ideal altimeter, 1 mg bias on the forward
    accelerometer: the north velocity error oscillates with the Schuler period."""
    lat, h, dt = np.radians(45.0), 0.0, 1.0
    C_nb = np.eye(3)
    g = earth.gravity_mps2(lat, h)
    f_b = C_nb.T @ np.array([0, 0, -g])
    w_b = C_nb.T @ earth.omega_ie_n(lat)
    bias = np.array([9.81e-3, 0, 0])
    sd = Strapdown(NavState(lat, 0.0, h, np.zeros(3), euler_to_quat(np.zeros(3))))
    n = 3 * 5070
    v_err = np.empty(n)
    for k in range(n):
        s = sd.step(w_b * dt, (f_b + bias) * dt, dt)
        s.h_m = np.asarray(h)
        s.v_n_mps[2] = 0.0
        v_err[k] = s.v_n_mps[0]
    t = (np.arange(n) + 1) * dt
    idx = np.nonzero(np.diff(np.sign(v_err)) < 0)[0]      # downward zero crossings
    t_cross = t[idx] - v_err[idx] * dt / (v_err[idx + 1] - v_err[idx])
    period_min = np.mean(np.diff(t_cross)) / 60.0
    r_n, r_e = earth.radii_m(lat)
    theory_min = 2 * np.pi * np.sqrt(np.sqrt(r_n * r_e) / g) / 60.0
    assert len(t_cross) >= 2
    assert abs(period_min - 84.4) / 84.4 < 0.01
    assert abs(period_min - theory_min) / theory_min < 0.005
    assert np.isclose(np.abs(v_err).max(), 9.81e-3 * np.sqrt(np.sqrt(r_n * r_e) / g), rtol=0.05)


def _coning_drift_rate(T, coning, theta=np.radians(1.0), omega=2 * np.pi * 2.0,
                       durations=(10.0, 20.0)):
    """Attitude drift rate (rad/s) of a pure attitude integrator under classic coning,
    as the slope between two run lengths (removes the first step's start-up error)."""
    errs = []
    for dur in durations:
        n = int(round(dur / T))
        t = np.arange(n + 1) * T
        dth = np.stack([np.full(n, -2 * omega * np.sin(theta / 2) ** 2 * T),
                        np.sin(theta) * (np.cos(omega * t[1:]) - np.cos(omega * t[:-1])),
                        np.sin(theta) * (np.sin(omega * t[1:]) - np.sin(omega * t[:-1]))], -1)
        q = rotvec_to_quat(theta * np.array([0, 1.0, 0]))
        prev = None
        for k in range(n):
            q = quat_normalize(quat_mul(q, rotvec_to_quat(
                body_rotation_vector(dth[k], prev if coning else None))))
            prev = dth[k]
        q_true = rotvec_to_quat(theta * np.array([0, np.cos(omega * t[-1]), np.sin(omega * t[-1])]))
        errs.append(np.linalg.norm(quat_to_rotvec(quat_mul(quat_conj(q_true), q))))
    return (errs[1] - errs[0]) / (durations[1] - durations[0])


def test_coning_correction_cuts_drift_as_theory_predicts():
    """Classic coning (half-angle 1 deg, 2 Hz): without correction the drift rate is
    sin^2(th) (wT - sin wT) / 2T ~ w sin^2 th (wT)^2 / 12; with the two-sample correction
    the residual is w sin^2(th) (wT)^4 / 60 (leading term) -- two orders of wT better."""
    theta, omega = np.radians(1.0), 2 * np.pi * 2.0
    for T in (0.01, 0.005):
        x = omega * T
        uncorrected = _coning_drift_rate(T, False)
        corrected = _coning_drift_rate(T, True)
        theory_unc = 0.5 * np.sin(theta) ** 2 * (x - np.sin(x)) / T
        theory_cor = (0.5 * np.sin(theta) ** 2 * (x - np.sin(x))
                      - np.sin(theta) ** 2 * np.sin(x / 2) ** 2 * np.sin(x) / 3) / T
        assert np.isclose(uncorrected, theory_unc, rtol=0.01)
        assert np.isclose(corrected, theory_cor, rtol=0.05)
        assert np.isclose(corrected, omega * np.sin(theta) ** 2 * x**4 / 60, rtol=0.05)
        assert corrected < uncorrected * x**2 / 2


def test_batch_equals_single_stream(paper_gnss_trajectory, rng):
    t, dth, dv = paper_gnss_trajectory.imu_increments(100.0, t_end_s=30.0)
    truth = paper_gnss_trajectory.state_at(t[:1])
    base = _initial_state(truth)
    B = 4
    batch = NavState.broadcast(base, B)
    batch.v_n_mps += rng.normal(size=(B, 3))
    noise = rng.normal(size=(len(dth), B, 3)) * 1e-5
    sd_b = Strapdown(batch)
    singles = [Strapdown(NavState(base.lat_rad, base.lon_rad, base.h_m, batch.v_n_mps[i],
                                  base.q_nb)) for i in range(B)]
    for k in range(len(dth)):
        sd_b.step(dth[k] + noise[k], dv[k], 0.01)
        for i in range(B):
            singles[i].step(dth[k] + noise[k, i], dv[k], 0.01)
    for i in range(B):
        assert np.allclose(sd_b.state.v_n_mps[i], singles[i].state.v_n_mps[...], atol=1e-12)
        assert np.allclose(sd_b.state.q_nb[i], singles[i].state.q_nb, atol=1e-14)
        assert np.allclose(sd_b.state.lat_rad[i], singles[i].state.lat_rad, atol=1e-15)


def test_rate_samples_to_increments():
    omega = np.array([0.1, -0.2, 0.3])
    f = np.array([0.0, 0.0, -9.8])
    dth, dv = increments_from_rates(omega, f, 0.02)
    assert np.allclose(dth, omega * 0.02) and np.allclose(dv, f * 0.02)
    integ = RateIntegrator()
    integ.push(omega, f, 0.02)
    dth2, _ = integ.push(2 * omega, f, 0.02)
    assert np.allclose(dth2, 1.5 * omega * 0.02)            # trapezoid of 1x and 2x


def test_static_solution_stays_put():
    """Stationary with ideal increments (Earth rate and gravity only), 600 s at 100 Hz."""
    lat, h = np.radians(56.3), 150.0
    C_nb = euler_to_dcm(np.radians([2.0, -1.0, 30.0]))
    f_b = C_nb.T @ np.array([0, 0, -earth.gravity_mps2(lat, h)])
    w_b = C_nb.T @ earth.omega_ie_n(lat)
    state = NavState.broadcast(NavState(lat, 0.2, h, np.zeros(3), euler_to_quat(
        np.radians([2.0, -1.0, 30.0]))), 3)
    sd = Strapdown(state)
    dth = np.broadcast_to(w_b * 0.01, (3, 3))
    dv = np.broadcast_to(f_b * 0.01, (3, 3))
    for _ in range(60000):
        sd.step(dth, dv, 0.01)
    assert np.abs(sd.state.v_n_mps).max() < 1e-3
    assert np.abs(attitude_error_psi(quat_to_dcm(sd.state.q_nb), C_nb)).max() < 1e-7
