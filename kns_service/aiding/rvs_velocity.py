"""Doppler ground velocity measurement model (SPEC §1.3, §1.4): Vx (forward) and Vz
(right) in antenna axes a, which differ from the body axes by the small misalignment
gamma (C_ab = I - [gamma x]), late by tau_rvs, with a scale factor k:

    y = (1 + k) [C_ab C_bn v_n(t - tau)]_{x,y} + noise,  3 sigma = 0.5 + 0.005 V.

With the estimates (gamma^, tau^, k^) and the INS history, z = y^ - y and, to first order
(v_b the INS body velocity at t - tau^, M = (1 + k^) C_ab^ C_bn^):

    dz/d(dv)    = M                          (and -tau^ M [f_n x] for psi, as for GNSS)
    dz/d(psi)   = -M [v_n x] - tau^ M [f_n x]
    dz/d(gamma) = -(1 + k^) [v_b x]   (residual misalignment gamma - gamma^)
    dz/d(tau)   = d/dt (M v_n)        (residual latency tau - tau^)
    dz/d(k)     = -[C_ab^ v_b]
rows x, y (forward, right) of each.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..configschema import param
from ..nav.attitude import quat_to_dcm, skew

_EYE3 = np.eye(3)


@dataclass(frozen=True)
class DopplerConfig:
    """The filter's belief about the Doppler velocity sensor."""

    latency_s: float = param(0.3, min=0.0, max=3.0, unit="s",
                             doc="nominal latency compensated from the INS history")
    sigma3_const_mps: float = param(0.5, min=0.0, unit="m/s")
    sigma3_per_v: float = param(0.005, min=0.0, doc="3 sigma per m/s of speed")
    min_speed_mps: float = param(2.0, min=0.0, unit="m/s", doc="below this: not fused")

    def sigma_mps(self, speed_mps):
        """1-sigma error (m/s) of each channel at the speed (m/s)."""
        return (self.sigma3_const_mps + self.sigma3_per_v * np.abs(speed_mps)) / 3.0


def doppler_prediction(nav, t_s):
    """Predicted antenna velocity (B, 3) and the pieces of its Jacobian at t - tau^:
    (y_hat, M, v_b, v_n, C_ab, f_n, dy/dt, tau^, k^)."""
    tau = nav.est.extra["tau_rvs"][:, 0]
    gamma = nav.est.extra["gamma"]
    k = nav.est.extra["k_rvs"][:, 0]
    t = t_s - tau
    v_n, a_n, f_n, q = nav.history_at(t, with_attitude=True)
    C_bn = np.swapaxes(quat_to_dcm(q), -1, -2)
    C_ab = _EYE3 - skew(gamma)
    M = (1.0 + k)[:, None, None] * (C_ab @ C_bn)
    v_b = np.einsum("bij,bj->bi", C_bn, v_n)
    y_hat = np.einsum("bij,bj->bi", M, v_n)
    # d/dt (M v_n): the attitude change over the history step, numerically
    dt = 0.05
    v2, _, _, q2 = nav.history_at(t + dt, with_attitude=True)
    M2 = (1.0 + k)[:, None, None] * (C_ab @ np.swapaxes(quat_to_dcm(q2), -1, -2))
    dy_dt = (np.einsum("bij,bj->bi", M2, v2) - y_hat) / dt
    return y_hat, M, v_b, v_n, C_ab, f_n, dy_dt, tau, k


def doppler_measurement(nav, layout, t_s: float, vx_a_mps, vz_a_mps, cfg: DopplerConfig):
    """(innovation (B,2), H (B,2,n), R (B,2,2), speed_ok (B,)) of a Doppler sample."""
    y_hat, M, v_b, v_n, C_ab, f_n, dy_dt, tau, k = doppler_prediction(nav, t_s)
    y = np.array([vx_a_mps, vz_a_mps], dtype=float).T         # (B, 2)
    z = y_hat[:, :2] - y
    B = nav.B
    H = np.zeros((B, 2, layout.n))
    if "dv" in layout:
        H[:, :, layout["dv"]] = M[:, :2, :]
    elif "dv_h" in layout:
        H[:, :, layout["dv_h"]] = M[:, :2, :2]
    if "psi" in layout:
        H[:, :, layout["psi"]] = (-(M @ skew(v_n))
                                  - tau[:, None, None] * (M @ skew(f_n)))[:, :2, :]
    if "gamma" in layout:
        H[:, :, layout["gamma"]] = -(1.0 + k)[:, None, None] * skew(v_b)[:, :2, :]
    if "tau_rvs" in layout:
        H[:, :, layout["tau_rvs"].start] = dy_dt[:, :2]
    if "k_rvs" in layout:
        H[:, :, layout["k_rvs"].start] = -np.einsum("bij,bj->bi", C_ab, v_b)[:, :2]
    speed = np.sqrt(np.add.reduce(v_b * v_b, axis=-1))          # |v_b|
    sig = cfg.sigma_mps(speed)
    R = np.zeros((B, 2, 2))
    R[:, 0, 0] = R[:, 1, 1] = sig**2
    # the INS velocity noise of the last tau, in antenna axes (as for GNSS velocity)
    q = nav.velocity_noise_over(tau)
    M_xy = M[:, :2, :]
    R += (M_xy * q[:, None, :]) @ np.swapaxes(M_xy, -1, -2)       # M_xy diag(q) M_xy^T
    return z, H, R, speed >= cfg.min_speed_mps
