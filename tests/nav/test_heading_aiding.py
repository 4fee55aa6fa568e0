"""The autopilot's yaw as a heading measurement (kns_service.aiding.heading): the Jacobian
by finite differences through the filter's own feedback, in a turn (tilted, so that the
horizontal terms matter), and its control."""
from dataclasses import replace

import numpy as np
import pytest

from kns_service.aiding.heading import HeadingConfig, HeadingControl, heading_measurement, yaw_of
from kns_service.nav.attitude import quat_to_dcm, quat_to_euler
from kns_service.nav.filter import FilterConfig, NavFilter
from kns_service.nav.strapdown import NavState

T_S = 530.0                              # in a turn (paper-gnss): banked


def _filter(tr, heading=HeadingConfig(enabled=True)):
    t, dth, dv = tr.imu_increments(100.0, t_end_s=T_S + 1.0)
    k0 = int((T_S - 1.0) * 100)
    st = tr.state_at(t[k0:k0 + 1])
    nav = NavState.broadcast(NavState(st.lat_rad[0], st.lon_rad[0], st.h_m[0], st.v_n_mps[0],
                                      st.q_nb[0]), 1)
    f = NavFilter(replace(FilterConfig(), heading=heading), nav, 0.01,
                  t0_s=t[k0])
    for k in range(k0, len(dth)):
        f.propagate(dth[k], dv[k], 0.01)
    return f


def test_heading_H_matches_finite_differences(paper_gnss_trajectory):
    f0 = _filter(paper_gnss_trajectory)
    L = f0.layout
    roll, pitch, _ = quat_to_euler(f0.ins.state.q_nb)[0]
    assert abs(roll) > np.radians(5.0)          # the case has horizontal terms
    yaw_meas = np.array([0.3])
    z0, H, R = heading_measurement(f0, L, f0.t_s, yaw_meas, HeadingConfig(sigma_deg=2.0))
    assert R[0, 0, 0] == pytest.approx(np.radians(2.0) ** 2)
    eps = 3e-3
    for i in range(3):
        z = []
        for sign in (1.0, -1.0):
            f = _filter(paper_gnss_trajectory)
            f.x[:, L["psi"].start + i] = -sign * eps   # feedback of -eps: INS error +eps
            f.feedback()
            z.append(heading_measurement(f, L, f.t_s, yaw_meas, HeadingConfig())[0])
        fd = (z[0] - z[1])[0, 0] / (2 * eps)
        col = H[0, 0, L["psi"].start + i]
        assert abs(fd - col) < 0.02 * max(1.0, abs(col)), (i, fd, col)
    assert np.abs(H[0, 0, L["psi"].start:L["psi"].start + 2]).max() > 0.02
    # the bias state: feeding back -eps raises its error by eps
    z = []
    for sign in (1.0, -1.0):
        f = _filter(paper_gnss_trajectory)
        f.x[:, L["heading_bias"]] = -sign * eps
        f.feedback()
        z.append(heading_measurement(f, L, f.t_s, yaw_meas, HeadingConfig())[0])
    fd = (z[0] - z[1])[0, 0] / (2 * eps)
    assert fd == pytest.approx(H[0, 0, L["heading_bias"].start], abs=1e-6)
    assert H[0, 0, L["heading_bias"].start] == -1.0


def test_yaw_jacobian_matches_finite_differences_when_pitched(rng):
    """Large pitch: the horizontal terms (-C00 C20 / s, -C10 C20 / s) are of order tan(pitch)."""
    from kns_service.aiding.heading import yaw_jacobian
    from kns_service.nav.attitude import euler_to_quat, rotvec_to_quat, quat_mul
    for _ in range(5):
        e = np.array([[rng.uniform(-0.6, 0.6), rng.uniform(-1.0, 1.0), rng.uniform(-3, 3)]])
        q = euler_to_quat(e)
        J = yaw_jacobian(quat_to_dcm(q))[0]
        assert np.abs(J[:2]).max() > 0.1
        for i in range(3):
            d = np.zeros((1, 3))
            d[0, i] = 1e-6
            yp = yaw_of(quat_to_dcm(quat_mul(rotvec_to_quat(d), q)))[0]
            ym = yaw_of(quat_to_dcm(quat_mul(rotvec_to_quat(-d), q)))[0]
            assert (yp - ym) / 2e-6 == pytest.approx(J[i], rel=1e-4, abs=1e-6)


def test_heading_innovation_is_wrapped(paper_gnss_trajectory):
    f = _filter(paper_gnss_trajectory)
    _, _, _, q = f.history_at(np.array([f.t_s]), with_attitude=True)
    yaw = yaw_of(quat_to_dcm(q))[0]
    for off in (2 * np.pi, -2 * np.pi, 0.0):
        z, _, _ = heading_measurement(f, f.layout, f.t_s, np.array([yaw + 0.01 + off]),
                                      HeadingConfig())
        assert z[0, 0] == pytest.approx(-0.01, abs=1e-9)


def test_heading_control_corrects_a_heading_error_at_its_interval(paper_gnss_trajectory):
    # GIVEN the INS heading 5 deg off, its variance saying so
    f = _filter(paper_gnss_trajectory)
    true_yaw = quat_to_euler(f.ins.state.q_nb)[0][2]
    f.x[:, f.layout["psi"].start + 2] = np.radians(5.0)
    f.feedback()
    f.P[:, f.layout["psi"].start + 2, f.layout["psi"].start + 2] = np.radians(6.0) ** 2
    ctl = HeadingControl(HeadingConfig(enabled=True, sigma_deg=1.0, min_interval_s=1.0, max_tilt_deg=60.0))
    roll, pitch, _ = quat_to_euler(f.ins.state.q_nb)[0]
    # WHEN the true yaw comes at 10 Hz for 0.35 s: one update only (the interval)
    fused = [ctl.push(f, f.t_s + 0.1 * k, roll, pitch, true_yaw) for k in range(4)]
    assert fused == [True, False, False, False] and ctl.updates == 1
    # THEN the heading error is mostly removed (5 deg, sigma 6 against 1 deg white and the
    # bias's 3 deg: 78 % of it)
    err = np.angle(np.exp(1j * (quat_to_euler(f.ins.state.q_nb)[0][2] - true_yaw)))
    assert abs(np.degrees(err)) < 1.5
    # AND tilted beyond max_tilt_deg nothing is fused
    assert not ctl.push(f, f.t_s + 5.0, np.radians(65.0), 0.0, true_yaw)


@pytest.mark.parametrize("bias_sigma_deg, learnt", [(3.0, True), (0.0, False)])
def test_a_biased_autopilot_yaw_is_learnt_not_followed(paper_gnss_trajectory, bias_sigma_deg,
                                                       learnt):
    """GIVEN the INS heading right and known (0.2 deg, as GNSS makes it) and the autopilot's
    yaw 3 deg off the truth, WHEN 30 of its yaws are fused, THEN with the bias state the
    bias is learnt (within 0.5 deg of 3) and the heading stays within 0.2 deg; without it
    (bias sigma 0) the heading is pulled more than a degree towards the biased yaw."""
    cfg = HeadingConfig(enabled=True, sigma_deg=1.0, bias_sigma_deg=bias_sigma_deg, min_interval_s=0.0,
                        max_tilt_deg=60.0)
    f = _filter(paper_gnss_trajectory, cfg)
    i = f.layout["psi"].start + 2
    f.P[:, i, :] = f.P[:, :, i] = 0.0
    f.P[:, i, i] = np.radians(0.2) ** 2
    true_yaw = quat_to_euler(f.ins.state.q_nb)[0][2]
    roll, pitch, _ = quat_to_euler(f.ins.state.q_nb)[0]
    ctl = HeadingControl(cfg)
    for k in range(30):
        assert ctl.push(f, f.t_s, roll, pitch, true_yaw + np.radians(3.0))
    err_deg = np.degrees(np.angle(np.exp(1j * (quat_to_euler(f.ins.state.q_nb)[0][2] - true_yaw))))
    if learnt:
        assert abs(err_deg) < 0.2
        assert np.degrees(f.est.extra["heading_bias"][0, 0]) == pytest.approx(3.0, abs=0.5)
    else:
        assert err_deg > 1.0
