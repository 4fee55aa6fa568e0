"""The error model's F and the GNSS measurement H against finite differences of the
nonlinear mechanization and measurement functions."""
import numpy as np
import pytest

from kns_service.aiding.gnss import GnssEpoch, position_measurement, velocity_measurement
from kns_service.nav import earth
from kns_service.nav.attitude import attitude_error_psi, quat_mul, quat_to_dcm, rotvec_to_quat
from kns_service.nav.error_model import ErrorModelConfig, continuous_F, misalignment_matrix
from kns_service.nav.filter import FilterConfig, NavFilter
from kns_service.nav.kalman import discretize
from kns_service.nav.state_layout import StateLayout
from kns_service.nav.strapdown import NavState, Strapdown

LAYOUT = StateLayout(("dr", "dv", "psi", "bg", "ba", "sg", "sa", "mg"))
EPS = {"dr": 5.0, "dv": 0.05, "psi": 5e-5, "bg": 2e-6, "ba": 2e-3, "sg": 1e-4, "sa": 1e-4,
       "mg": 1e-4}


def _perturbed(state: NavState, block, axis, eps):
    s = state.copy()
    r_n, r_e = earth.radii_m(s.lat_rad)
    if block == "dr":
        d = np.zeros(3)
        d[axis] = eps
        s.lat_rad = s.lat_rad + d[0] / (r_n + s.h_m)
        s.lon_rad = s.lon_rad + d[1] / ((r_e + s.h_m) * np.cos(s.lat_rad))
        s.h_m = s.h_m - d[2]
    elif block == "dv":
        s.v_n_mps = s.v_n_mps.copy()
        s.v_n_mps[axis] += eps
    elif block == "psi":
        psi = np.zeros(3)
        psi[axis] = eps
        s.q_nb = quat_mul(rotvec_to_quat(-psi), s.q_nb)      # C_est = (I - [psi x]) C
    return s


def _errors(est: NavState, ref: NavState):
    dr = earth.position_error_ned_m(est.lat_rad, est.lon_rad, est.h_m,
                                    ref.lat_rad, ref.lon_rad, ref.h_m)
    return np.concatenate([dr, est.v_n_mps - ref.v_n_mps,
                           attitude_error_psi(quat_to_dcm(est.q_nb), quat_to_dcm(ref.q_nb))])


@pytest.mark.parametrize("t0", [160.0, 530.0])          # in a turn; during acceleration
def test_F_matches_mechanization_finite_differences(paper_gnss_trajectory, t0):
    tr = paper_gnss_trajectory
    rate, T = 100.0, 2.0
    t, dth, dv = tr.imu_increments(rate, t_end_s=t0 + T)
    k0 = int(t0 * rate)
    dth, dv = dth[k0:], dv[k0:]
    st = tr.state_at(t[k0:k0 + 1])
    nom0 = NavState(st.lat_rad[0], st.lon_rad[0], st.h_m[0], st.v_n_mps[0], st.q_nb[0])
    cfg = ErrorModelConfig(gyro_bias_tau_s=1e9, accel_bias_tau_s=1e9)

    def run(s0, bias_g=np.zeros(3), bias_a=np.zeros(3), sg=np.zeros(3), sa=np.zeros(3),
            mg=np.zeros(6), collect_phi=False):
        N = misalignment_matrix(mg)
        sd = Strapdown(s0)
        Phi = np.eye(LAYOUT.n)
        for k in range(len(dth)):
            s = sd.state
            if collect_phi:
                F = continuous_F(LAYOUT, cfg, quat_to_dcm(s.q_nb)[None], dv[k][None] * rate,
                                 dth[k][None] * rate, np.atleast_1d(s.lat_rad),
                                 np.atleast_1d(s.h_m), s.v_n_mps[None])
                Phi = discretize(F, np.zeros(LAYOUT.n_ins), 1 / rate)[0][0] @ Phi
            sd.step(dth[k] * (1 + sg) + N @ dth[k] + bias_g / rate,
                    dv[k] * (1 + sa) + bias_a / rate, 1 / rate)
        return sd.state, Phi

    nominal, Phi = run(nom0, collect_phi=True)
    rows = slice(0, 9)
    for block in LAYOUT.blocks:
        for axis in range(LAYOUT[block].stop - LAYOUT[block].start):
            eps = EPS[block]
            e = np.zeros(LAYOUT[block].stop - LAYOUT[block].start)
            e[axis] = eps
            # the residual sensor errors are measured-minus-true: the increments carry them
            kw = {"bg": {"bias_g": e}, "ba": {"bias_a": e}, "sg": {"sg": e},
                  "sa": {"sa": e}, "mg": {"mg": e}}.get(block, {})
            start = nom0 if kw else _perturbed(nom0, block, axis, eps)
            pert, _ = run(start, **kw)
            fd = _errors(pert, nominal) / eps
            col = Phi[rows, LAYOUT[block].start + axis]
            scale = np.abs(col).max() + 1e-12
            assert np.allclose(fd, col, atol=0.03 * scale), (block, axis, fd, col)


def _filter_with_history(paper_gnss_trajectory, t0=525.0):
    tr = paper_gnss_trajectory
    t, dth, dv = tr.imu_increments(100.0, t_end_s=t0 + 3.0)
    k0 = int(t0 * 100)
    st = tr.state_at(t[k0:k0 + 1])
    nav = NavState.broadcast(NavState(st.lat_rad[0], st.lon_rad[0], st.h_m[0],
                                      st.v_n_mps[0], st.q_nb[0]), 1)
    f = NavFilter(FilterConfig(), nav, 0.01, t0_s=t[k0])
    for k in range(k0, len(dth)):
        f.propagate(dth[k], dv[k], 0.01)
    return f, tr.state_at(t[-1:])


def test_gnss_H_matches_finite_differences(paper_gnss_trajectory):
    f0, truth = _filter_with_history(paper_gnss_trajectory)
    L = f0.layout
    epoch = GnssEpoch(f0.t_s, truth.lat_rad, truth.lon_rad, truth.h_m,
                      paper_gnss_trajectory.state_at(f0.t_s - 1.1).v_n_mps, np.array([True]))
    zp0, Hp, _ = position_measurement(f0, L, epoch, 0.2)
    zv0, Hv, _ = velocity_measurement(f0, L, epoch, 0.02, True)
    for block, eps in (("dr", 3.0), ("dv", 0.05), ("tau_gnss", 0.02)):
        for i in range(L[block].stop - L[block].start):
            f, _ = _filter_with_history(paper_gnss_trajectory)
            f.x[:, L[block].start + i] = -eps    # feedback subtracts: the error becomes +eps
            f.feedback()
            zp, _, _ = position_measurement(f, L, epoch, 0.2)
            zv, _, _ = velocity_measurement(f, L, epoch, 0.02, True)
            j = L[block].start + i
            assert np.allclose((zp - zp0)[0] / eps, Hp[0, :, j], atol=2e-3), (block, i)
            if block == "tau_gnss":
                # the estimate moved by -eps, so the residual latency state moved by +eps
                assert np.allclose((zv - zv0)[0] / eps, Hv[0, :, j], rtol=0.05, atol=0.05)
            else:
                assert np.allclose((zv - zv0)[0] / eps, Hv[0, :, j], atol=2e-3), (block, i)


def test_reported_covariance_includes_the_time_since_the_last_propagation(
        paper_gnss_trajectory):
    """Between propagations (every 1 / cov_rate_hz) the covariance a solution reports is
    P carried to the present: what committing the propagation there would give, with
    P itself untouched until then."""
    tr = paper_gnss_trajectory
    t, dth, dv = tr.imu_increments(100.0, t_end_s=531.0)
    k0 = 53000
    st = tr.state_at(t[k0:k0 + 1])
    nav = NavState.broadcast(NavState(st.lat_rad[0], st.lon_rad[0], st.h_m[0],
                                      st.v_n_mps[0], st.q_nb[0]), 1)
    f = NavFilter(FilterConfig(cov_rate_hz=10.0), nav, 0.01, t0_s=t[k0])
    for k in range(k0, k0 + 14):                       # one propagation, then 4 steps
        f.propagate(dth[k], dv[k], 0.01)
    m = f.layout.n_ins
    before = f.P[:, :m, :m].copy()
    now = f.ins_covariance_now()
    assert np.array_equal(f.P[:, :m, :m], before)       # nothing committed
    assert (np.diagonal(now, axis1=-2, axis2=-1) > np.diagonal(before, axis1=-2, axis2=-1)).all()
    f.propagate_covariance()
    assert np.allclose(now, f.P[:, :m, :m], rtol=1e-12, atol=1e-18)


def test_levelling_couples_tilt_to_the_accelerometer_bias():
    """Levelling on a biased accelerometer tilts the INS by the bias's image: the tilt
    error psi_N, psi_E of level(f_b + ba) against level(f_b), by finite differences, is
    what couple_tilt_to_accel_bias puts into P (P[psi_h, ba] = L P_ba)."""
    from kns_service.nav.alignment import level
    from kns_service.nav.attitude import euler_to_dcm, euler_to_quat
    lat, h, yaw = np.radians(55.0), 200.0, np.radians(40.0)
    C_true = euler_to_dcm(np.array([[np.radians(5.0), np.radians(-3.0), yaw]]))[0]
    f_b = -C_true.T @ earth.gravity_n(np.array([lat]), np.array([h]))[0]
    nav = NavState(np.array([lat]), np.array([0.3]), np.array([h]), np.zeros((1, 3)),
                   euler_to_quat(np.array([[*level(f_b), yaw]])))
    f = NavFilter(FilterConfig(), nav, 0.01)
    L_ = f.layout
    sigma_ba = np.sqrt(f.P[0, L_["ba"].start, L_["ba"].start])
    f.couple_tilt_to_accel_bias()
    cross = f.P[0, L_["psi"].start:L_["psi"].start + 2, L_["ba"]] / sigma_ba**2
    for axis in range(3):
        d = np.zeros(3)
        d[axis] = 0.05                                              # m/s^2
        C_est = euler_to_dcm(np.array([[*level(f_b + d), yaw]]))[0]
        psi = attitude_error_psi(C_est[None], C_true[None])[0]
        assert np.allclose(psi[:2], cross[:, axis] * 0.05, atol=2e-5), (axis, psi, cross)
