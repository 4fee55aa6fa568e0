"""Fixed-wing zero-sideslip model (kns_service.aiding.sideslip): its Jacobian by finite
differences through the filter's own feedback, and when its control fuses."""
from dataclasses import replace

import numpy as np
import pytest

from kns_service.aiding.sideslip import SideslipConfig, SideslipControl, sideslip_measurement
from kns_service.nav.attitude import quat_to_dcm
from kns_service.nav.filter import FilterConfig, NavFilter
from kns_service.nav.strapdown import NavState

T_S = 530.0                              # in a turn: every attitude axis has a signal


def _filter(tr, wind_ne=(3.0, -2.0)):
    """A filter with the wind states (and no drag), run on ideal increments up to T_S."""
    t, dth, dv = tr.imu_increments(100.0, t_end_s=T_S + 1.0)
    k0 = int((T_S - 1.0) * 100)
    st = tr.state_at(t[k0:k0 + 1])
    nav = NavState.broadcast(NavState(st.lat_rad[0], st.lon_rad[0], st.h_m[0], st.v_n_mps[0],
                                      st.q_nb[0]), 1)
    cfg = replace(FilterConfig(), sideslip=SideslipConfig(enabled=True))
    f = NavFilter(cfg, nav, 0.01, t0_s=t[k0])
    assert "wind" in f.layout and "drag_mu" not in f.layout
    f.est.extra["wind"][:] = wind_ne
    for k in range(k0, len(dth)):
        f.propagate(dth[k], dv[k], 0.01)
    return f


def test_sideslip_prediction_is_the_body_y_air_velocity(paper_gnss_trajectory):
    f = _filter(paper_gnss_trajectory)
    st = f.ins.state
    u_b = quat_to_dcm(st.q_nb)[0].T @ (st.v_n_mps[0] - np.array([3.0, -2.0, 0.0]))
    z, _, R = sideslip_measurement(f, f.layout, SideslipConfig())
    assert z[0, 0] == pytest.approx(u_b[1], abs=1e-9)
    assert R[0, 0, 0] == pytest.approx(SideslipConfig().sigma_mps ** 2)


@pytest.mark.parametrize("block,eps", [("dv", 0.05), ("wind", 0.05), ("psi", 3e-3)])
def test_sideslip_H_matches_finite_differences(paper_gnss_trajectory, block, eps):
    f0 = _filter(paper_gnss_trajectory)
    L = f0.layout
    _, H, _ = sideslip_measurement(f0, L, SideslipConfig())
    for i in range(L[block].stop - L[block].start):
        z = []
        for sign in (1.0, -1.0):
            f = _filter(paper_gnss_trajectory)
            f.x[:, L[block].start + i] = -sign * eps
            f.feedback()
            z.append(sideslip_measurement(f, L, SideslipConfig())[0][0, 0])
        fd = (z[0] - z[1]) / (2 * eps)          # central: second-order terms cancel
        col = H[0, 0, L[block].start + i]
        assert np.isclose(fd, col, rtol=0.02, atol=2e-3 * max(1.0, abs(col))), (block, i, fd, col)


def test_sideslip_control_fuses_each_period_while_flying(paper_gnss_trajectory):
    f = _filter(paper_gnss_trajectory)
    ctl = SideslipControl(SideslipConfig(enabled=True, period_s=1.0, min_speed_mps=8.0))
    fused = [ctl.push(f, 0.01) for _ in range(300)]
    assert ctl.updates == 3 and sum(fused) == 3
    f.ins.state.v_n_mps[:] = (3.0, 4.0, 0.0)                # 5 m/s: taxiing, not flying
    assert not any(ctl.push(f, 0.01) for _ in range(300)) and ctl.updates == 3


def test_drag_and_sideslip_exclude_each_other():
    from kns_service.aiding.drag import DragConfig
    with pytest.raises(ValueError, match="drag.enabled and sideslip.enabled"):
        FilterConfig(drag=DragConfig(enabled=True), sideslip=SideslipConfig(enabled=True))
