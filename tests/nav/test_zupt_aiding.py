"""Zero-velocity and zero-rate updates (kns_service.aiding.zupt): Jacobians by finite
differences through the filter's own feedback, and the stationary-on-the-ground rule."""
from dataclasses import replace

import numpy as np
import pytest

from kns_service.aiding.ground import GroundHeight
from kns_service.aiding.zupt import (ZuptConfig, ZuptControl, zero_rate_measurement,
                                     zero_velocity_measurement)
from kns_service.nav.attitude import euler_to_quat
from kns_service.nav.earth import G0_MPS2, omega_ie_n
from kns_service.nav.attitude import quat_to_dcm
from kns_service.nav.filter import FilterConfig, NavFilter
from kns_service.nav.strapdown import NavState

DT = 0.01
LAT, H0 = np.radians(-35.36), 584.0


def _still_filter(v_n=(0.0, 0.0, 0.0), bias_dps=(0.0, 0.0, 0.0)):
    """A filter at rest (level, heading 30 deg) run for 1 s on ideal increments of a
    vehicle at rest (gravity, the earth rate), with a gyro bias estimate."""
    q = euler_to_quat(np.array([[0.02, -0.01, np.radians(30.0)]]))
    nav = NavState(np.array([LAT]), np.array([2.6]), np.array([H0]), np.array([v_n], float), q)
    f = NavFilter(FilterConfig(), nav, DT)
    f.est.gyro_bias_radps[:] = np.radians(bias_dps)
    C_bn = quat_to_dcm(q)[0].T
    w_b = C_bn @ omega_ie_n(np.array([LAT]))[0]
    f_b = C_bn @ np.array([0.0, 0.0, -G0_MPS2])
    for _ in range(100):
        f.propagate((w_b * DT)[None], (f_b * DT)[None], DT)
    return f, w_b, f_b


def test_zero_velocity_H_matches_finite_differences():
    f0, _, _ = _still_filter(v_n=(0.3, -0.2, 0.1))
    L = f0.layout
    z0, H, R = zero_velocity_measurement(f0, L, f0.t_s, ZuptConfig(velocity_sigma_mps=0.05))
    assert np.allclose(R[0], np.eye(3) * 0.0025)
    for i in range(3):
        z = []
        for sign in (1.0, -1.0):
            f, _, _ = _still_filter(v_n=(0.3, -0.2, 0.1))
            f.x[:, L["dv"].start + i] = -sign * 0.01
            f.feedback()
            z.append(zero_velocity_measurement(f, L, f.t_s, ZuptConfig())[0][0])
        assert np.allclose((z[0] - z[1]) / 0.02, H[0, :, L["dv"].start + i], atol=1e-6)


def test_zero_rate_H_matches_finite_differences():
    f0, w_b, _ = _still_filter(bias_dps=(0.05, -0.02, 0.1))
    L = f0.layout
    w_c = (w_b - f0.est.gyro_bias_radps[0] + np.radians([0.05, -0.02, 0.1]))[None]
    z0, H, _ = zero_rate_measurement(f0, L, f0.t_s, w_c - f0.est.gyro_bias_radps * 0, ZuptConfig())
    for i in range(3):
        z = []
        for sign in (1.0, -1.0):
            f, _, _ = _still_filter(bias_dps=(0.05, -0.02, 0.1))
            f.x[:, L["bg"].start + i] = sign * 1e-4     # the bias estimate moves by +-1e-4
            f.feedback()
            # the same raw rate, compensated with the moved estimate
            w = w_c + f0.est.gyro_bias_radps - f.est.gyro_bias_radps
            z.append(zero_rate_measurement(f, L, f.t_s, w, ZuptConfig())[0][0])
        # x_bg = b - b^: moving b^ by +eps is x_bg by -eps
        fd = -(z[0] - z[1]) / 2e-4
        assert np.allclose(fd, H[0, :, L["bg"].start + i], atol=1e-6), (i, fd)


def test_zupt_control_fuses_standing_still_on_the_ground_only():
    cfg = ZuptConfig(enabled=True, window_s=0.5)
    # GIVEN a filter at rest whose velocity is 0.4 m/s north in error
    f, w_b, f_b = _still_filter(v_n=(0.4, 0.0, 0.0))
    ctl = ZuptControl(cfg, GroundHeight(H0))
    fused = [ctl.push(f, w_b * DT, f_b * DT, DT, height_aided=True) for _ in range(100)]
    # THEN an update each 0.5 s window, and the velocity error is gone
    assert sum(fused) == 2 and ctl.updates == 2
    assert np.abs(f.ins.state.v_n_mps[0]).max() < 0.05
    # WHEN the same still IMU but 30 m above the alignment height (a hover, steady cruise)
    f2, w_b, f_b = _still_filter(v_n=(0.4, 0.0, 0.0))
    f2.ins.state.h_m[:] = H0 + 30.0
    ctl2 = ZuptControl(cfg, GroundHeight(H0))
    assert not any(ctl2.push(f2, w_b * DT, f_b * DT, DT, height_aided=True) for _ in range(100))
    # AND a vibrating IMU on the ground (motors running) is not stationary
    ctl3 = ZuptControl(cfg, GroundHeight(H0))
    rng = np.random.default_rng(1)
    shaken = [ctl3.push(f, w_b * DT, (f_b + rng.normal(0, 0.5, 3)) * DT, DT, height_aided=True)
              for _ in range(100)]
    assert not any(shaken) and ctl3.stationary_windows == 0
