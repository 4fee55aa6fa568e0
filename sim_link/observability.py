"""How well can the Doppler calibration be estimated at all on a flight? A Cramér-Rao bound.

For the Doppler model of ``sensors/rvs.py`` (two channels, forward and right, in antenna
axes), the parameters theta = (gamma_x, gamma_y, gamma_z, k, tau) enter as

    y = (1 + k) [C_ab C_bn v_n(t - tau)]_{x,y} + e,   C_ab = I - [gamma x],
    dy/dgamma = -[v_b x]_{x,y},   dy/dk = [v_b]_{x,y},   dy/dtau = -[d v_b / dt]_{x,y},

at the truth (first order). The Fisher information of N samples with white noise of
sigma(V) (the paper's 3 sigma = 0.5 + 0.005 V) is J = sum_i H_i^T H_i / sigma_i^2, and with
the prior information P0^-1 the bound on any unbiased estimator is (J + P0^-1)^-1.

The bound is optimistic on purpose: it treats the INS velocity and attitude as perfectly
known. A filter that must also estimate them can only do worse, so a bound above a target
proves the target unreachable on that flight with that sensor.
"""
from __future__ import annotations

import numpy as np

from kns_service.nav.filter import InitialSigma

from .scenario import Scenario
from .sensors.common import ARCMIN_RAD

PARAMS = ("gamma_x", "gamma_y", "gamma_z", "k_rvs", "tau_rvs")


def doppler_information(scn: Scenario, t_from_s: float, t_to_s: float) -> np.ndarray:
    """Fisher information (5, 5) of the Doppler samples at the scenario's RVS rate in
    [t_from_s, t_to_s] about (gamma_x, gamma_y, gamma_z [rad], k [-], tau [s])."""
    traj = scn.trajectory.build()
    t = np.arange(np.ceil(t_from_s * scn.rvs.rate_hz), np.floor(t_to_s * scn.rvs.rate_hz) + 1)
    t = t / scn.rvs.rate_hz - scn.rvs.vel_latency_s
    st = traj.state_at(t)
    C_bn = np.swapaxes(st.C_nb, -1, -2)
    v_b = np.einsum("tij,tj->ti", C_bn, st.v_n_mps)
    # d v_b / dt: forward difference of the truth over 1 ms
    dt = 1e-3
    st2 = traj.state_at(t + dt)
    v_b2 = np.einsum("tij,tj->ti", np.swapaxes(st2.C_nb, -1, -2), st2.v_n_mps)
    dvb_dt = (v_b2 - v_b) / dt
    u, v, w = v_b[:, 0], v_b[:, 1], v_b[:, 2]
    z = np.zeros_like(u)
    # rows: forward, right; -[v_b x] = [[0, w, -v], [-w, 0, u], ...]
    H = np.stack([np.stack([z, w, -v, u, -dvb_dt[:, 0]], axis=-1),
                  np.stack([-w, z, u, v, -dvb_dt[:, 1]], axis=-1)], axis=1)
    speed = np.linalg.norm(st.v_n_mps, axis=-1)
    sigma = scn.rvs.sigma_vel_mps(speed)
    return np.einsum("tki,tkj,t->ij", H, H, 1.0 / sigma**2)


def doppler_crlb(scn: Scenario, t_from_s: float | None = None, t_to_s: float | None = None,
                 prior_sigma=None) -> dict[str, float]:
    """Cramér-Rao bound (1 sigma) of each Doppler parameter over [t_from_s, t_to_s]
    (default: the RVS window of the scenario to its end): gamma in arcmin, k unitless,
    tau in s. ``prior_sigma`` (5,) adds the prior information; default: the scenario's
    mounting sigma for gamma, the filter's initial sigmas for k and tau."""
    t0 = (scn.timeline.rvs_on_s or 0.0) if t_from_s is None else t_from_s
    t1 = scn.trajectory.build().duration_s if t_to_s is None else t_to_s
    J = doppler_information(scn, max(t0, scn.rvs.vel_latency_s), t1)
    if prior_sigma is None:
        ini = InitialSigma()
        prior_sigma = (scn.rvs.gamma_sigma_arcmin * ARCMIN_RAD,) * 3 + (ini.k_rvs, ini.tau_rvs_s)
    p = np.asarray(prior_sigma, float)
    cov = np.linalg.inv(J + np.diag(1.0 / p**2))
    sd = np.sqrt(np.diag(cov))
    out = {name: float(s) for name, s in zip(PARAMS, sd)}
    for name in PARAMS[:3]:
        out[name] /= ARCMIN_RAD
    return out
