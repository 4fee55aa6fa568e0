"""Barometric height with a bias state (kns_service.aiding.baro): the Jacobian by finite
differences through the filter's own feedback, the pressure-height law, and its control."""
from dataclasses import replace

import numpy as np
import pytest

from kns_service.aiding.baro import BaroConfig, BaroControl, baro_height_m, baro_measurement
from kns_service.nav.filter import FilterConfig, NavFilter
from kns_service.nav.strapdown import NavState

T_S = 530.0


def _filter(tr, bias_m=0.7):
    t, dth, dv = tr.imu_increments(100.0, t_end_s=T_S + 1.0)
    k0 = int((T_S - 1.0) * 100)
    st = tr.state_at(t[k0:k0 + 1])
    nav = NavState.broadcast(NavState(st.lat_rad[0], st.lon_rad[0], st.h_m[0], st.v_n_mps[0],
                                      st.q_nb[0]), 1)
    f = NavFilter(replace(FilterConfig(), baro=BaroConfig(enabled=True)), nav, 0.01, t0_s=t[k0])
    f.est.extra["baro_bias"][:] = bias_m
    for k in range(k0, len(dth)):
        f.propagate(dth[k], dv[k], 0.01)
    return f


@pytest.mark.parametrize("block,index,eps", [("dr", 2, 0.05), ("baro_bias", 0, 0.05),
                                             ("dr", 0, 0.05), ("dv", 2, 0.05)])
def test_baro_H_matches_finite_differences(paper_gnss_trajectory, block, index, eps):
    f0 = _filter(paper_gnss_trajectory)
    L = f0.layout
    h_meas = np.array([f0.ins.state.h_m[0] + 3.0])
    z0, H, R = baro_measurement(f0, L, f0.t_s, h_meas, BaroConfig(sigma_m=0.4))
    assert R[0, 0, 0] == pytest.approx(0.16)
    assert z0[0, 0] == pytest.approx(-3.0 + 0.7, abs=1e-6)      # h^ - (h_meas - b^)
    z = []
    for sign in (1.0, -1.0):
        f = _filter(paper_gnss_trajectory)
        f.x[:, L[block].start + index] = -sign * eps   # feedback of -eps: error +eps
        f.feedback()
        z.append(baro_measurement(f, L, f.t_s, h_meas, BaroConfig())[0][0, 0])
    fd = (z[0] - z[1]) / (2 * eps)
    assert fd == pytest.approx(H[0, 0, L[block].start + index], abs=1e-3)


def test_pressure_height_is_the_standard_atmosphere():
    # ICAO: 1013.25 hPa at 0 m, 898.76 hPa at 1000 m, 794.95 hPa at 2000 m
    assert baro_height_m(89876.0, 101325.0) == pytest.approx(1000.0, abs=1.0)
    assert baro_height_m(79495.0, 101325.0) == pytest.approx(2000.0, abs=2.0)
    assert baro_height_m(101325.0, 101325.0) == 0.0


def test_baro_control_takes_its_reference_then_corrects_the_height(paper_gnss_trajectory):
    # GIVEN a filter whose height is 4 m too high, its variance saying so
    f = _filter(paper_gnss_trajectory, bias_m=0.0)
    L = f.layout
    h_true = float(f.ins.state.h_m[0])
    ctl = BaroControl(BaroConfig(enabled=True, sigma_m=0.3, bias_sigma_m=0.1, min_interval_s=0.2))
    p0 = 95000.0
    # WHEN the first pressure comes: it is the reference (no update)
    assert not ctl.push(f, f.t_s, "fc/baro", p0)
    assert ctl.h0_m == pytest.approx(h_true)
    f.x[:, L["dr"].start + 2] = -4.0                 # INS height error +4 m (fed back)
    f.feedback()
    f.P[:, L["dr"].start + 2, L["dr"].start + 2] = 25.0
    f.P[:, L["baro_bias"], L["baro_bias"]] = 0.01       # the bias known to 0.1 m
    # THEN a pressure of the reference level pulls the height back; 0.1 s later nothing
    assert ctl.push(f, f.t_s + 0.2, "fc/baro", p0)
    assert not ctl.push(f, f.t_s + 0.3, "fc/baro", p0)
    assert abs(float(f.ins.state.h_m[0]) - h_true) < 0.5
    # AND a second barometer is not mixed in
    assert not ctl.push(f, f.t_s + 5.0, "fc/other", p0 - 500.0)
