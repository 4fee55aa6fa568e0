"""Rotor-drag measurement model (kns_service.aiding.drag): Jacobians by finite differences
through the filter's own feedback, and the airborne rule of its control."""
from dataclasses import replace

import numpy as np
import pytest

from kns_service.aiding.drag import DragConfig, DragControl, drag_measurement
from kns_service.aiding.ground import GroundHeight
from kns_service.nav import calibration
from kns_service.nav.attitude import quat_to_dcm
from kns_service.nav.filter import FilterConfig, NavFilter
from kns_service.nav.strapdown import NavState

T_S = 530.0                              # in a turn: every attitude axis has a signal
RAW_DV_B = np.array([[0.4, -0.3, -1.9]])  # raw increment over 0.2 s (m/s)
WINDOW_S = 0.2


def _filter(tr, wind_ne=(3.0, -2.0)):
    """A filter with the drag states, run on ideal increments up to T_S, with non-zero
    drag estimates (wind, coefficients, offset, accelerometer bias)."""
    t, dth, dv = tr.imu_increments(100.0, t_end_s=T_S + 1.0)
    k0 = int((T_S - 1.0) * 100)
    st = tr.state_at(t[k0:k0 + 1])
    nav = NavState.broadcast(NavState(st.lat_rad[0], st.lon_rad[0], st.h_m[0], st.v_n_mps[0],
                                      st.q_nb[0]), 1)
    cfg = replace(FilterConfig(scale_factors=True), drag=DragConfig(enabled=True))
    f = NavFilter(cfg, nav, 0.01, t0_s=t[k0])
    f.est.extra["wind"][:] = wind_ne
    f.est.extra["drag_mu"][:] = (0.25, 0.18)
    f.est.extra["drag_c"][:] = (0.05, -0.1)
    f.est.accel_bias_mps2[:] = (0.02, -0.03, 0.01)
    f.est.accel_scale[:] = (1e-3, -2e-3, 0.0)
    for k in range(k0, len(dth)):
        f.propagate(dth[k], dv[k], 0.01)
    return f


def _z(f, k=(0.0, 0.0)):
    _, dv_c = f.compensate(np.zeros((1, 3)), RAW_DV_B, WINDOW_S)
    return drag_measurement(f, f.layout, f.t_s, dv_c / WINDOW_S, DragConfig(quadratic_per_m=k))


@pytest.mark.parametrize("k", [(0.0, 0.0), (0.03, 0.05)])
@pytest.mark.parametrize("block,eps", [("dv", 0.05), ("wind", 0.05), ("drag_mu", 1e-3),
                                       ("drag_c", 0.01), ("ba", 0.01), ("sa", 1e-3),
                                       ("psi", 3e-3)])
def test_drag_H_matches_finite_differences(paper_gnss_trajectory, block, eps, k):
    """With the quadratic (body) drag term too (ArduCopter SITL's quad: k 0.032 /m)."""
    f0 = _filter(paper_gnss_trajectory)
    L = f0.layout
    z0, H, R = _z(f0, k)
    assert np.allclose(R[0], np.eye(2) * DragConfig().sigma_mps2 ** 2)
    n = L[block].stop - L[block].start
    for i in range(2 if block in ("ba", "sa") else n):      # drag sees only x, y of ba, sa
        z = []
        for sign in (1.0, -1.0):
            f = _filter(paper_gnss_trajectory)
            # feedback of -eps: INS error +eps, sensor estimate -eps (its residual +eps)
            f.x[:, L[block].start + i] = -sign * eps
            f.feedback()
            z.append(_z(f, k)[0])
        fd = (z[0] - z[1])[0] / (2 * eps)       # central: second-order terms cancel
        col = H[0, :, L[block].start + i]
        assert np.abs(col).max() > 1e-3, (block, i, col)       # the case has a signal
        assert np.allclose(fd, col, rtol=0.02, atol=1e-3 * max(1.0, np.abs(col).max())), \
            (block, i, fd, col)


def test_drag_prediction_is_the_model(paper_gnss_trajectory):
    """f^ = -mu (C_bn (v - w))_xy + c: zero innovation for the specific force it predicts."""
    f = _filter(paper_gnss_trajectory)
    v_n, _, _, q = f.history_at(np.array([f.t_s]), with_attitude=True)
    v_rel_b = quat_to_dcm(q)[0].T @ (v_n[0] - np.array([3.0, -2.0, 0.0]))
    f_b = np.array([[-0.25 * v_rel_b[0] + 0.05, -0.18 * v_rel_b[1] - 0.1, -9.8]])
    z, _, _ = drag_measurement(f, f.layout, f.t_s, f_b, DragConfig())
    assert np.allclose(z, 0.0, atol=1e-9)


def test_drag_control_fuses_airborne_only_and_keeps_the_decision_unaided(
        paper_gnss_trajectory):
    f = _filter(paper_gnss_trajectory)
    h = float(f.ins.state.h_m[0])
    cfg = DragConfig(enabled=True, sigma_mps2=1.0)
    steps = int(round(WINDOW_S / 0.01))
    on_ground = DragControl(cfg, GroundHeight(h - 0.5))           # 0.5 m above the ground: landed
    for _ in range(steps):
        on_ground.push(f, RAW_DV_B[0] / steps, 0.01, height_aided=True)
    assert not on_ground.airborne and on_ground.updates == 0
    flying = DragControl(cfg, GroundHeight(h - 50.0))
    for _ in range(steps):
        flying.push(f, RAW_DV_B[0] / steps, 0.01, height_aided=True)
    assert flying.airborne and flying.updates == 1
    # an unaided INS height says nothing: the last decision holds
    flying.ground.h_m = h + 10.0
    for _ in range(steps):
        flying.push(f, RAW_DV_B[0] / steps, 0.01, height_aided=False)
    assert flying.airborne and flying.updates == 2


def test_drag_calibration_carries_over_a_restart_but_not_the_wind(paper_gnss_trajectory):
    f = _filter(paper_gnss_trajectory)
    stored = calibration.extract(f)
    assert stored["drag_mu"]["value"] == pytest.approx([0.25, 0.18])
    assert "wind" not in stored
    g = _filter(paper_gnss_trajectory, wind_ne=(0.0, 0.0))
    g.est.extra["drag_mu"][:] = 0.2
    assert {"drag_mu", "drag_c"} <= set(calibration.apply(g, stored))
    assert np.allclose(g.est.extra["drag_mu"], [0.25, 0.18])
    assert np.allclose(g.est.extra["drag_c"], [0.05, -0.1])
    i = g.layout["drag_mu"].start
    assert np.isclose(np.sqrt(g.P[0, i, i]), stored["drag_mu"]["sigma"][0])


@pytest.mark.parametrize("sigma_v_mps,learns", [(0.1, True), (1.13, False), (3.0, False)])
def test_drag_coefficients_learnt_only_while_the_velocity_is_known(
        paper_gnss_trajectory, sigma_v_mps, learns):
    """mu is corrected while the horizontal velocity is known to learn_max_sigma_mps (the
    root sum of north and east: 0.8 m/s per axis is 1.13); beyond (a long outage), the
    update considers it without moving it or its variance."""
    f = _filter(paper_gnss_trajectory)
    dv = f.layout["dv"].start + np.arange(2)
    f.P[0, dv, :] = f.P[0, :, dv] = 0.0
    f.P[0, dv, dv] = sigma_v_mps**2 / 2.0
    mu = f.layout["drag_mu"]
    mu0, var0 = f.est.extra["drag_mu"].copy(), np.diag(f.P[0])[mu].copy()
    ctl = DragControl(DragConfig(enabled=True, sigma_mps2=0.2, learn_max_sigma_mps=1.0),
                      GroundHeight(float(f.ins.state.h_m[0]) - 50.0))
    steps = int(round(WINDOW_S / 0.01))
    for _ in range(steps):
        ctl.push(f, RAW_DV_B[0] / steps, 0.01, height_aided=True)
    assert ctl.updates == 1
    moved = np.abs(f.est.extra["drag_mu"] - mu0).max()
    shrunk = (var0 - np.diag(f.P[0])[mu]).max()
    if learns:
        assert moved > 1e-4 and shrunk > 1e-6
    else:
        assert moved == 0.0 and shrunk == pytest.approx(0.0, abs=1e-15)
