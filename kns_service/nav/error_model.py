"""Continuous-time INS error model: F and the noise PSD Qc for a state layout.

Full model (psi-angle form in NED, Titterton & Weston §12.3; SPEC §1.1; docs/error_model.md):

    dr'  = dv
    dv'  = [f_n x] psi + C_nb (ba + diag(f_b) sa) + dg(dr) - (2 w_ie + w_en) x dv + [v x] M dv
    psi' = -w_in x psi + M dv - C_nb (bg + diag(w_ib_b) sg)

with M = d(w_en)/d(dv) and dg = diag(-g/R, -g/R, 2g/R) dr. The paper's reduced model
(SPEC §1.4) keeps ``dv_h' = ([f_n x] psi)_h + xi_V``, ``psi' = xi_psi``, ``tau' = 0``.
Biases are first-order Gauss-Markov; the GNSS correlated position error is a critically
damped second-order shaping filter per axis; latencies, misalignment and scale factors
are random constants.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..configschema import param
from . import earth
from .attitude import skew
from .state_layout import StateLayout


@dataclass(frozen=True)
class ErrorModelConfig:
    """The filter's belief about the sensors (not the simulator's truth)."""

    vrw_mps_per_sqrt_s: float = param(5e-4, min=0.0, unit="m/s/sqrt(s)", doc="accel white noise")
    arw_rad_per_sqrt_s: float = param(3e-6, min=0.0, unit="rad/sqrt(s)", doc="gyro white noise")
    gyro_bias_sigma_radps: float = param(5e-7, min=0.0, unit="rad/s",
                                         doc="initial uncertainty (turn-on bias)")
    gyro_bias_tau_s: float = param(3600.0, min=1.0, unit="s")
    gyro_bias_drift_sigma_radps: float | None = param(
        None, min=0.0, unit="rad/s",
        doc="in-run drift (first-order Markov, gyro_bias_tau_s) on top of a constant turn-on "
            "bias: the bias state then does not decay and takes the drift's short-time PSD "
            "2 sigma^2 / tau as a random walk; default: the whole bias is one Markov process "
            "of gyro_bias_sigma_radps")
    accel_bias_sigma_mps2: float = param(3e-3, min=0.0, unit="m/s^2",
                                         doc="initial uncertainty (turn-on bias)")
    accel_bias_tau_s: float = param(3600.0, min=1.0, unit="s")
    accel_bias_drift_sigma_mps2: float | None = param(
        None, min=0.0, unit="m/s^2",
        doc="in-run drift (first-order Markov, accel_bias_tau_s) on top of a constant turn-on "
            "bias, as for the gyro; default: the whole bias is one Markov process of "
            "accel_bias_sigma_mps2")
    gyro_rate_psd_s: float = param(5e-8, min=0.0, unit="rad^2/s per (rad/s)^2",
                                   doc="attitude noise about each body axis per squared body "
                                       "rate about the two others: unmodelled gyro "
                                       "misalignment (not used with misalignment states)")
    gyro_scale_rate_psd_s: float = param(5e-8, min=0.0, unit="rad^2/s per (rad/s)^2",
                                         doc="attitude noise about each body axis per squared "
                                             "rate about it: unmodelled gyro scale factor "
                                             "(not used with scale-factor states)")
    gyro_scale_sigma: float = param(1e-4, min=0.0)
    gyro_misalign_sigma_rad: float = param(1e-4, min=0.0, unit="rad",
                                           doc="each off-diagonal element of the gyro "
                                               "sensing matrix (with misalignment states)")
    accel_scale_sigma: float = param(3e-4, min=0.0)
    gnss_pos_sys_h_sigma_m: float = param(1.0, min=0.0, unit="m")
    gnss_pos_sys_v_sigma_m: float = param(6.0, min=0.0, unit="m")
    gnss_pos_corr_sigma_m: float = param(0.5, min=0.0, unit="m")
    gnss_pos_corr_tau_s: float = param(30.0, min=0.1, unit="s")
    gnss_vel_sys_sigma_mps: float = param(0.025, min=0.0, unit="m/s")
    tau_gnss_psd_s2ps: float = param(1e-9, min=0.0, unit="s^2/s", doc="latency random walk")
    paper_xi_v_psd: float = param(1e-3, min=0.0, unit="(m/s)^2/s", doc="paper model xi_V")
    paper_xi_psi_psd: float = param(1e-9, min=0.0, unit="rad^2/s", doc="paper model xi_Psi")
    gamma_psd_rad2ps: float = param(1e-12, min=0.0, unit="rad^2/s")
    tau_rvs_psd_s2ps: float = param(1e-9, min=0.0, unit="s^2/s")
    k_rvs_psd_ps: float = param(1e-12, min=0.0, unit="1/s")


def _omega_en_dv(lat_rad, h_m):
    """M = d(omega_en_n)/d(v_n), shape (B, 3, 3)."""
    r_n, r_e = earth.radii_m(lat_rad)
    M = np.zeros(np.shape(lat_rad) + (3, 3))
    M[..., 0, 1] = 1.0 / (r_e + h_m)
    M[..., 1, 0] = -1.0 / (r_n + h_m)
    M[..., 2, 1] = -np.tan(lat_rad) / (r_e + h_m)
    return M


def continuous_F(layout: StateLayout, cfg: ErrorModelConfig, C_nb, f_b, omega_ib_b,
                 lat_rad, h_m, v_n):
    """F of the INS blocks, (B, n_ins, n_ins), at the current solution; f_b (m/s^2) and
    omega_ib_b (rad/s) are the compensated sensor outputs averaged over the propagation
    interval. The other blocks have the constant transition of :func:`static_transition`."""
    B = C_nb.shape[0]
    F = np.zeros((B, layout.n_ins, layout.n_ins))
    f_n = np.einsum("bij,bj->bi", C_nb, f_b)
    Ff = skew(f_n)
    if "dv_h" in layout:                                     # the paper's reduced filter
        F[:, layout["dv_h"], layout["psi"]] = Ff[:, :2, :]
    else:
        w_ie = earth.omega_ie_n(lat_rad)
        w_en = earth.omega_en_n(lat_rad, h_m, v_n)
        M = _omega_en_dv(lat_rad, h_m)
        dv, psi = layout["dv"], layout["psi"]
        F[:, dv, psi] = Ff
        F[:, dv, dv] = -skew(2.0 * w_ie + w_en) + skew(v_n) @ M
        F[:, psi, psi] = -skew(w_ie + w_en)
        F[:, psi, dv] = M
        if "dr" in layout:
            dr = layout["dr"]
            F[:, dr, dv] = np.eye(3)
            g = earth.gravity_mps2(lat_rad, h_m)
            r = np.sqrt(np.prod(earth.radii_m(lat_rad), axis=0)) + h_m
            idx = np.arange(3)
            F[:, dv.start + idx, dr.start + idx] = (np.array([-1.0, -1.0, 2.0])
                                                    * (g / r)[:, None])
        if "ba" in layout:
            F[:, dv, layout["ba"]] = C_nb
            if cfg.accel_bias_drift_sigma_mps2 is None:
                F[:, layout["ba"], layout["ba"]] = -np.eye(3) / cfg.accel_bias_tau_s
        if "bg" in layout:
            F[:, psi, layout["bg"]] = -C_nb
            if cfg.gyro_bias_drift_sigma_radps is None:
                F[:, layout["bg"], layout["bg"]] = -np.eye(3) / cfg.gyro_bias_tau_s
        if "sa" in layout:
            F[:, dv, layout["sa"]] = C_nb * f_b[:, None, :]
        if "sg" in layout:
            F[:, psi, layout["sg"]] = -C_nb * omega_ib_b[:, None, :]
        if "mg" in layout:
            F[:, psi, layout["mg"]] = -C_nb @ misalignment_rate_jacobian(omega_ib_b)
    return F


def misalignment_rate_jacobian(omega_b):
    """d(N omega)/d(N_xy, N_xz, N_yx, N_yz, N_zx, N_zy), (B, 3, 6), for the off-diagonal
    sensing-matrix elements N and the body rate omega_b (B, 3)."""
    J = np.zeros(omega_b.shape[:-1] + (3, 6))
    wx, wy, wz = omega_b[..., 0], omega_b[..., 1], omega_b[..., 2]
    J[..., 0, 0], J[..., 0, 1] = wy, wz
    J[..., 1, 2], J[..., 1, 3] = wx, wz
    J[..., 2, 4], J[..., 2, 5] = wx, wy
    return J


def misalignment_matrix(m6):
    """The off-diagonal matrix N (B, 3, 3) of the six elements (B, 6) in the order of
    :func:`misalignment_rate_jacobian`."""
    N = np.zeros(m6.shape[:-1] + (3, 3))
    N[..., 0, 1], N[..., 0, 2], N[..., 1, 0] = m6[..., 0], m6[..., 1], m6[..., 2]
    N[..., 1, 2], N[..., 2, 0], N[..., 2, 1] = m6[..., 3], m6[..., 4], m6[..., 5]
    return N


def static_transition(layout: StateLayout, cfg: ErrorModelConfig, dt_s: float):
    """Exact transition (n - n_ins, n - n_ins) of the blocks with constant dynamics:
    identity for random constants, exp(A dt) of the GNSS shaping filter per axis."""
    from scipy.linalg import expm

    m = layout.n - layout.n_ins
    Phi = np.eye(m)
    if "gnss_pc" in layout:
        beta = 1.0 / cfg.gnss_pos_corr_tau_s
        blk = expm(np.array([[0.0, 1.0], [-beta**2, -2.0 * beta]]) * dt_s)
        s = layout["gnss_pc"].start - layout.n_ins
        for a in range(3):
            Phi[s + 2 * a:s + 2 * a + 2, s + 2 * a:s + 2 * a + 2] = blk
    return Phi


def rate_attitude_psd(layout: StateLayout, cfg: ErrorModelConfig, C_nb, omega_ib_b):
    """Attitude noise PSD (B, 3) on the nav axes (rad^2/s) of the gyro misalignment and
    scale factor, where they have no states, at the body rate omega_ib_b (B, 3) rad/s: per
    body axis i, q_i = psd_cross * sum_{j != i} w_j^2 + psd_along * w_i^2, taken to the nav
    axes as the diagonal of C_nb diag(q) C_bn."""
    w2 = omega_ib_b * omega_ib_b
    cross = 0.0 if "mg" in layout else cfg.gyro_rate_psd_s
    along = 0.0 if "sg" in layout else cfg.gyro_scale_rate_psd_s
    q_b = cross * (w2.sum(axis=-1, keepdims=True) - w2) + along * w2
    return np.einsum("bij,bj->bi", C_nb * C_nb, q_b)


def noise_psd(layout: StateLayout, cfg: ErrorModelConfig):
    """Diagonal of the continuous noise PSD Qc, shape (n,)."""
    q = np.zeros(layout.n)

    def put(block, value):
        if block in layout:
            q[layout[block]] = value

    if "dv_h" in layout:
        put("dv_h", cfg.paper_xi_v_psd)
        put("psi", cfg.paper_xi_psi_psd)
    else:
        put("dv", cfg.vrw_mps_per_sqrt_s**2)
        put("psi", cfg.arw_rad_per_sqrt_s**2)
    drift_g = (cfg.gyro_bias_sigma_radps if cfg.gyro_bias_drift_sigma_radps is None
               else cfg.gyro_bias_drift_sigma_radps)
    drift_a = (cfg.accel_bias_sigma_mps2 if cfg.accel_bias_drift_sigma_mps2 is None
               else cfg.accel_bias_drift_sigma_mps2)
    put("bg", 2.0 * drift_g**2 / cfg.gyro_bias_tau_s)
    put("ba", 2.0 * drift_a**2 / cfg.accel_bias_tau_s)
    put("tau_gnss", cfg.tau_gnss_psd_s2ps)
    put("gamma", cfg.gamma_psd_rad2ps)
    put("tau_rvs", cfg.tau_rvs_psd_s2ps)
    put("k_rvs", cfg.k_rvs_psd_ps)
    if "gnss_pc" in layout:
        beta = 1.0 / cfg.gnss_pos_corr_tau_s
        s = layout["gnss_pc"].start
        for a in range(3):
            q[s + 2 * a + 1] = 4.0 * beta**3 * cfg.gnss_pos_corr_sigma_m**2
    return q
