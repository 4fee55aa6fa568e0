"""The error model's F and the GNSS measurement H against finite differences of the
nonlinear mechanization and measurement functions."""
import numpy as np
import pytest

from kns_service.aiding.gnss import GnssEpoch, position_measurement, velocity_measurement
from kns_service.nav import earth
from kns_service.nav.attitude import attitude_error_psi, quat_mul, quat_to_dcm, rotvec_to_quat
from kns_service.nav.error_model import ErrorModelConfig, continuous_F, misalignment_matrix
from kns_service.nav.filter import FilterConfig, NavFilter
from kns_service.nav.kalman import transition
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
                Phi = transition(F, 1 / rate)[0] @ Phi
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


def _dense_F(layout, cfg, C_nb, f_b, w_b, lat, h, v_n):
    """F built with numpy from the module docstring's equations, block by block: the
    reference for the compiled fill of continuous_F."""
    from kns_service.nav.attitude import skew
    B = C_nb.shape[0]
    F = np.zeros((B, layout.n_ins, layout.n_ins))
    f_n = np.einsum("bij,bj->bi", C_nb, f_b)
    if "dv_h" in layout:
        F[:, layout["dv_h"], layout["psi"]] = skew(f_n)[:, :2, :]
        return F
    r_n, r_e = earth.radii_m(lat)
    M = np.zeros((B, 3, 3))
    M[:, 0, 1], M[:, 1, 0], M[:, 2, 1] = 1 / (r_e + h), -1 / (r_n + h), -np.tan(lat) / (r_e + h)
    w_ie, w_en = earth.omega_ie_n(lat), earth.omega_en_n(lat, h, v_n)
    dv, psi = layout["dv"], layout["psi"]
    F[:, dv, psi] = skew(f_n)
    F[:, dv, dv] = -skew(2 * w_ie + w_en) + skew(v_n) @ M
    F[:, psi, psi] = -skew(w_ie + w_en)
    F[:, psi, dv] = M
    dr = layout["dr"]
    F[:, dr, dv] = np.eye(3)
    g_r = earth.gravity_mps2(lat, h) / (np.sqrt(r_n * r_e) + h)
    F[:, dv, dr] = np.diag([-1.0, -1.0, 2.0]) * g_r[:, None, None]
    F[:, dv, layout["ba"]] = C_nb
    F[:, psi, layout["bg"]] = -C_nb
    F[:, layout["ba"], layout["ba"]] = -np.eye(3) / cfg.accel_bias_tau_s
    F[:, layout["bg"], layout["bg"]] = -np.eye(3) / cfg.gyro_bias_tau_s
    F[:, dv, layout["sa"]] = C_nb * f_b[:, None, :]
    F[:, psi, layout["sg"]] = -C_nb * w_b[:, None, :]
    J = np.zeros((B, 3, 6))            # d(N w)/d(N_xy, N_xz, N_yx, N_yz, N_zx, N_zy)
    J[:, 0, 0], J[:, 0, 1], J[:, 1, 2] = w_b[:, 1], w_b[:, 2], w_b[:, 0]
    J[:, 1, 3], J[:, 2, 4], J[:, 2, 5] = w_b[:, 2], w_b[:, 0], w_b[:, 1]
    F[:, psi, layout["mg"]] = -C_nb @ J
    return F


@pytest.mark.parametrize("blocks", [LAYOUT.blocks, ("dv_h", "psi", "tau_gnss")])
def test_compiled_F_matches_its_equations_block_by_block(rng, blocks):
    layout = StateLayout(blocks)
    cfg = ErrorModelConfig()
    B = 5
    C_nb = quat_to_dcm(rotvec_to_quat(rng.normal(size=(B, 3))))
    f_b = rng.normal(size=(B, 3)) * [1.0, 1.0, 9.8]
    w_b = rng.normal(size=(B, 3)) * 0.3
    lat, h = rng.uniform(-1.2, 1.2, B), rng.uniform(0.0, 3000.0, B)
    v_n = rng.normal(size=(B, 3)) * 50.0
    F = continuous_F(layout, cfg, C_nb, f_b, w_b, lat, h, v_n)
    ref = _dense_F(layout, cfg, C_nb, f_b, w_b, lat, h, v_n)
    assert np.allclose(F, ref, rtol=1e-12, atol=1e-300)
    one = continuous_F(layout, cfg, C_nb[:1], f_b[:1], w_b[:1], lat[:1], h[:1], v_n[:1])
    assert np.array_equal(one, F[:1])                 # one realization = a batch's first
    drift = ErrorModelConfig(gyro_bias_drift_sigma_radps=1e-7, accel_bias_drift_sigma_mps2=1e-4)
    if "ba" in layout:
        F_drift = continuous_F(layout, drift, C_nb, f_b, w_b, lat, h, v_n)
        assert np.all(F_drift[:, layout["ba"], layout["ba"]] == 0.0)
        assert np.all(F_drift[:, layout["bg"], layout["bg"]] == 0.0)


def test_history_interpolation_matches_np_interp(paper_gnss_trajectory, rng):
    """history_at/position_at (a compiled bracket-and-blend) against np.interp on the
    history in time order, inside it and clipped at its ends, for a batch of 3."""
    from kns_service.nav.filter import ACCEL_BASELINE_S
    f1, _ = _filter_with_history(paper_gnss_trajectory)
    s1 = f1.ins.state
    one = NavState(s1.lat_rad[0], s1.lon_rad[0], s1.h_m[0], s1.v_n_mps[0], s1.q_nb[0])
    f = NavFilter(FilterConfig(), NavState.broadcast(one, 3), 0.01, t0_s=f1.t_s)
    tr = paper_gnss_trajectory
    t, dth, dv = tr.imu_increments(100.0, t_end_s=f1.t_s + 3.5)
    for k in range(int(round(f1.t_s * 100)), len(dth)):
        f.propagate(dth[k] + rng.normal(size=(3, 3)) * 1e-5, dv[k], 0.01)
    ring, ht = f._history()
    assert np.all(np.diff(ht) > 0)
    t_q = f.t_s + np.array([-5.0, -1.234, 0.5])         # before, inside, after the history

    def interp(buf, tq):
        return np.array([[np.interp(tq[b], ht, buf[ring, b, c]) for c in range(buf.shape[2])]
                         for b in range(3)])
    v, a, f_n, q = f.history_at(t_q, with_attitude=True)
    tc = np.clip(t_q, ht[0], ht[-1])
    assert np.allclose(v, interp(f._hist_v, tc), rtol=1e-13, atol=1e-12)
    assert np.allclose(f_n, interp(f._hist_f, tc), rtol=1e-13, atol=1e-12)
    q_ref = interp(f._hist_q, tc)
    assert np.allclose(q, q_ref / np.linalg.norm(q_ref, axis=-1, keepdims=True), atol=1e-14)
    lo = np.clip(tc - 0.5 * ACCEL_BASELINE_S, ht[0], ht[-1])
    hi = np.clip(tc + 0.5 * ACCEL_BASELINE_S, ht[0], ht[-1])
    a_ref = (interp(f._hist_v, hi) - interp(f._hist_v, lo)) / (hi - lo)[:, None]
    assert np.allclose(a, a_ref, rtol=1e-9, atol=1e-9)
    lat, lon, h = f.position_at(t_q)
    p_ref = interp(f._hist_p, tc)
    assert np.allclose(np.stack([lat, lon, h], -1), p_ref, rtol=1e-15, atol=1e-9)


def test_compiled_history_entry_and_feedback_match_the_numpy_expressions(paper_gnss_trajectory):
    """NavFilter's compiled history entry (_record) holds the state just integrated, and
    its compiled feedback (_feed_back_nav) moves dr, dv, psi into the solution and the
    history as the plain numpy expressions do (attitude by Rodrigues' DCM, not the
    quaternion kernels)."""
    from scipy.spatial.transform import Rotation
    f, _ = _filter_with_history(paper_gnss_trajectory)
    L, s = f.layout, f.ins.state
    i = (f._hist_i - 1) % len(f._hist_t)
    assert f._hist_t[i] == f.t_s
    assert np.array_equal(f._hist_v[i], s.v_n_mps)
    assert np.array_equal(f._hist_f[i], f.ins.last_dv_sf_n / 0.01)
    assert np.array_equal(f._hist_p[i], np.stack([s.lat_rad, s.lon_rad, s.h_m], -1))
    assert np.array_equal(f._hist_q[i], s.q_nb)
    s0 = s.copy()
    hp0, hv0, hq0 = f._hist_p.copy(), f._hist_v.copy(), f._hist_q.copy()
    x = np.zeros_like(f.x)
    dr, dv, psi = np.array([[3.0, -2.0, 1.5]]), np.array([[0.1, -0.2, 0.05]]), np.array(
        [[1e-3, -2e-3, 0.03]])                       # large enough for the history to follow
    x[:, L["dr"]], x[:, L["dv"]], x[:, L["psi"]] = dr, dv, psi
    x[:, L["ba"]] = 1e-3
    f.x = x.copy()
    f.feedback()
    s = f.ins.state
    r_n, r_e = earth.radii_m(s0.lat_rad)
    d_lat = dr[:, 0] / (r_n + s0.h_m)
    d_lon = dr[:, 1] / ((r_e + s0.h_m) * np.cos(s0.lat_rad))
    assert np.allclose(s.lat_rad, s0.lat_rad - d_lat, rtol=0, atol=1e-15)
    assert np.allclose(s.lon_rad, s0.lon_rad - d_lon, rtol=0, atol=1e-15)
    assert np.allclose(s.h_m, s0.h_m + dr[:, 2], rtol=0, atol=1e-9)
    assert np.allclose(s.v_n_mps, s0.v_n_mps - dv, rtol=0, atol=1e-12)
    R = Rotation.from_rotvec(psi).as_matrix()                # exp([psi x])
    assert np.allclose(quat_to_dcm(s.q_nb), R @ quat_to_dcm(s0.q_nb), rtol=0, atol=1e-14)
    assert s.q_nb[0, 0] >= 0 and abs(np.linalg.norm(s.q_nb) - 1.0) < 1e-15
    held = np.isfinite(f._hist_t)
    dp = np.stack([d_lat, d_lon, -dr[:, 2]], -1)[None]
    assert np.allclose(f._hist_p[held], (hp0 - dp)[held], rtol=0, atol=1e-9)
    assert np.allclose(f._hist_v[held], (hv0 - dv[None])[held], rtol=0, atol=1e-12)
    assert np.allclose(quat_to_dcm(f._hist_q[held]), R @ quat_to_dcm(hq0[held]), rtol=0,
                       atol=1e-14)
    assert np.allclose(f.est.accel_bias_mps2, 1e-3) and np.all(f.x == 0.0)


@pytest.mark.parametrize("dt", [0.1, 0.01])
def test_sampling_error_is_the_trapezoid_error_of_sampled_rates(dt):
    """SamplingError's per-step sigma equals the error the trapezoidal integration of rate
    samples (RateIntegrator) makes on a quadratic rate; on a linear rate it is zero."""
    from kns_service.nav.error_model import SamplingError
    from kns_service.nav.strapdown import RateIntegrator
    a = np.array([0.3, -0.2, 0.1])                       # rad/s^3 and m/s^4
    t = np.arange(0.0, 12 * dt, dt)
    for rate, err_per_step in ((lambda t: a * t**2, np.abs(a) * dt**3 / 6.0),
                               (lambda t: 0.5 + a * t, np.zeros(3))):
        integ, se = RateIntegrator(), SamplingError(1)
        errs = []
        for k, tk in enumerate(t):
            dth, dv = integ.push(rate(tk), rate(tk), dt)
            if k:                                       # (the first is rectangular)
                se.push(dth[None], dv[None], dt)
                exact = (a * (tk**3 - t[k - 1]**3) / 3.0 if err_per_step.any()
                         else 0.5 * dt + a * (tk**2 - t[k - 1]**2) / 2.0)
                errs.append(dth - exact)
        var_th, var_v = se.peek()
        steps = len(t) - 3                 # the first two pushed have no second difference
        # a constant x'': the errors keep their sign and add up
        assert np.allclose(var_th[0], (steps * err_per_step)**2, rtol=1e-6, atol=1e-20)
        assert np.allclose(var_v[0], var_th[0])
        assert np.allclose(np.abs(errs[1:]), err_per_step, rtol=1e-6, atol=1e-15)
        se.reset()
        assert not se.peek()[0].any()


def test_sampling_error_enters_the_covariance_once_on_the_nav_axes(paper_gnss_trajectory):
    """A filter of rate samples adds SamplingError's variance, turned to the nav axes, to the
    attitude and velocity covariance: in the uncommitted ins_covariance_now and at the
    propagation, after which it starts again; a filter of increments has none."""
    tr = paper_gnss_trajectory
    t, dth, dv = tr.imu_increments(100.0, t_end_s=531.0)
    k0 = 53000
    st = tr.state_at(t[k0:k0 + 1])
    f = {on: NavFilter(FilterConfig(cov_rate_hz=10.0),
                       NavState.broadcast(NavState(st.lat_rad[0], st.lon_rad[0], st.h_m[0],
                                                   st.v_n_mps[0], st.q_nb[0]), 1),
                       0.01, t0_s=t[k0], sampled_rates=on) for on in (False, True)}
    assert f[False]._sampling is None
    # a rate and force whose curvature flips each step: what 100 Hz samples cannot resolve
    sign = (-1.0) ** np.arange(10)
    kick_th, kick_v = np.array([2e-4, -1e-4, 3e-4]), np.array([2e-3, 1e-3, -1e-3])
    L = f[True].layout
    psi, vel = np.arange(L["psi"].start, L["psi"].stop), np.arange(L["dv"].start, L["dv"].stop)

    def steps(ks):
        for k in ks:
            for g in f.values():
                g.propagate(dth[k0 + k] + sign[k] * kick_th, dv[k0 + k] + sign[k] * kick_v, 0.01)

    steps(range(9))                                      # the propagation is due at the 10th
    var_th, var_v = f[True]._sampling.peek()
    assert (var_th > 0).all() and (var_v > 0).all()
    C2 = quat_to_dcm(f[True].ins.state.q_nb)[0] ** 2
    now = {on: np.diagonal(g.ins_covariance_now()[0]) for on, g in f.items()}
    assert np.allclose(now[True][psi] - now[False][psi], C2 @ var_th[0], rtol=1e-6)
    assert np.allclose(now[True][vel] - now[False][vel], C2 @ var_v[0], rtol=1e-6)
    steps([9])                                           # committed, then started again
    d_psi = np.diagonal(f[True].P[0])[psi] - np.diagonal(f[False].P[0])[psi]
    assert (d_psi > 0.9 * C2 @ var_th[0]).all()
    assert not f[True]._sampling.peek()[0].any()
