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

import functools
from dataclasses import dataclass

import numpy as np
from numba import njit

from ..configschema import param
from . import earth
from .attitude import as_batch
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


# the INS blocks in the order of the start indices handed to the F kernel
_F_BLOCKS = ("dr", "dv", "dv_h", "psi", "bg", "ba", "sg", "sa", "mg")


def continuous_F(layout: StateLayout, cfg: ErrorModelConfig, C_nb, f_b, omega_ib_b,
                 lat_rad, h_m, v_n):
    """F of the INS blocks, (B, n_ins, n_ins), at the current solution; f_b (m/s^2) and
    omega_ib_b (rad/s) are the compensated sensor outputs averaged over the propagation
    interval. The other blocks have the constant transition of :func:`static_transition`.
    The blocks (the module docstring's equations) are filled by a compiled loop over the
    realizations, so one realization and a batch share one code path."""
    B = np.shape(C_nb)[0]
    F = np.zeros((B, layout.n_ins, layout.n_ins))
    decay_ba = 0.0 if cfg.accel_bias_drift_sigma_mps2 is not None else 1.0 / cfg.accel_bias_tau_s
    decay_bg = 0.0 if cfg.gyro_bias_drift_sigma_radps is not None else 1.0 / cfg.gyro_bias_tau_s
    _fill_F(F, as_batch(C_nb, (B, 3, 3)), as_batch(f_b, (B, 3)), as_batch(omega_ib_b, (B, 3)),
            as_batch(lat_rad, (B,)), as_batch(h_m, (B,)), as_batch(v_n, (B, 3)),
            _block_starts(layout.blocks), decay_ba, decay_bg)
    return F


@functools.lru_cache(maxsize=16)
def _block_starts(blocks: tuple[str, ...]) -> np.ndarray:
    """First state of each block of ``_F_BLOCKS`` in the layout of ``blocks`` (-1: absent)."""
    layout = StateLayout(blocks)
    return np.array([layout[b].start if b in layout else -1 for b in _F_BLOCKS])


@njit(cache=True, error_model="numpy")
def _fill_F(F, C_nb, f_b, w_b, lat, h, v, starts, decay_ba, decay_bg):
    """The non-zero blocks of the INS error dynamics F (zeroed, (B, n_ins, n_ins), units
    1/s between the states' units) per realization b, the module docstring's equations in
    NED: from C_nb (body FRD -> NED), the compensated body-frame specific force f_b (m/s^2)
    and rate w_b (rad/s), geodetic lat (rad), h (m) and the NED velocity v (m/s).
    ``starts``: first state of each block of ``_F_BLOCKS`` (-1: absent); ``decay_*``: 1 /
    tau (1/s) of a bias modelled as one Markov process, 0 for a constant one under a
    drift."""
    dr, dv, dv_h, psi, bg, ba, sg, sa, mg = (starts[0], starts[1], starts[2], starts[3],
                                             starts[4], starts[5], starts[6], starts[7],
                                             starts[8])
    w_e = earth.OMEGA_IE_RADPS
    for b in range(F.shape[0]):
        C = C_nb[b]
        f_n0 = C[0, 0] * f_b[b, 0] + C[0, 1] * f_b[b, 1] + C[0, 2] * f_b[b, 2]
        f_n1 = C[1, 0] * f_b[b, 0] + C[1, 1] * f_b[b, 1] + C[1, 2] * f_b[b, 2]
        f_n2 = C[2, 0] * f_b[b, 0] + C[2, 1] * f_b[b, 1] + C[2, 2] * f_b[b, 2]
        if dv_h >= 0:                                      # the paper's reduced filter
            _put_skew(F, b, dv_h, psi, f_n0, f_n1, f_n2, 1.0, 2)
            continue
        r_n, r_e = earth.radii_scalar_m(lat[b])
        re_h, rn_h = r_e + h[b], r_n + h[b]
        v0, v1, v2 = v[b, 0], v[b, 1], v[b, 2]
        tan_l = np.tan(lat[b])
        wie0, wie2 = w_e * np.cos(lat[b]), -w_e * np.sin(lat[b])
        wen0, wen1, wen2 = v1 / re_h, -v0 / rn_h, -v1 * tan_l / re_h
        # M = d(omega_en_n)/d(v_n): M01, M10, M21 the only non-zero elements
        m01, m10, m21 = 1.0 / re_h, -1.0 / rn_h, -tan_l / re_h
        _put_skew(F, b, dv, psi, f_n0, f_n1, f_n2, 1.0, 3)
        # dv, dv: -[(2 w_ie + w_en) x] + [v x] M
        _put_skew(F, b, dv, dv, 2.0 * wie0 + wen0, wen1, 2.0 * wie2 + wen2, -1.0, 3)
        F[b, dv + 0, dv + 0] += -v2 * m10
        F[b, dv + 0, dv + 1] += v1 * m21
        F[b, dv + 1, dv + 1] += v2 * m01 - v0 * m21
        F[b, dv + 2, dv + 0] += v0 * m10
        F[b, dv + 2, dv + 1] += -v1 * m01
        _put_skew(F, b, psi, psi, wie0 + wen0, wen1, wie2 + wen2, -1.0, 3)
        F[b, psi + 0, dv + 1] = m01
        F[b, psi + 1, dv + 0] = m10
        F[b, psi + 2, dv + 1] = m21
        if dr >= 0:
            g_r = earth.gravity_scalar_mps2(lat[b], h[b]) / (np.sqrt(r_n * r_e) + h[b])
            for i in range(3):
                F[b, dr + i, dv + i] = 1.0
            F[b, dv + 0, dr + 0] = -g_r
            F[b, dv + 1, dr + 1] = -g_r
            F[b, dv + 2, dr + 2] = 2.0 * g_r
        for i in range(3):
            for j in range(3):
                if ba >= 0:
                    F[b, dv + i, ba + j] = C[i, j]
                if bg >= 0:
                    F[b, psi + i, bg + j] = -C[i, j]
                if sa >= 0:
                    F[b, dv + i, sa + j] = C[i, j] * f_b[b, j]
                if sg >= 0:
                    F[b, psi + i, sg + j] = -C[i, j] * w_b[b, j]
            if ba >= 0 and decay_ba > 0.0:
                F[b, ba + i, ba + i] = -decay_ba
            if bg >= 0 and decay_bg > 0.0:
                F[b, bg + i, bg + i] = -decay_bg
            if mg >= 0:
                # -C_nb d(N w)/d(N_xy, N_xz, N_yx, N_yz, N_zx, N_zy) for the off-diagonal
                # sensing-matrix elements N (misalignment_matrix) and the body rate w
                wx, wy, wz = w_b[b, 0], w_b[b, 1], w_b[b, 2]
                F[b, psi + i, mg + 0] = -C[i, 0] * wy
                F[b, psi + i, mg + 1] = -C[i, 0] * wz
                F[b, psi + i, mg + 2] = -C[i, 1] * wx
                F[b, psi + i, mg + 3] = -C[i, 1] * wz
                F[b, psi + i, mg + 4] = -C[i, 2] * wx
                F[b, psi + i, mg + 5] = -C[i, 2] * wy


@njit(cache=True, error_model="numpy")
def _put_skew(F, b, row, col, x, y, z, sign, rows):
    """F[b, row:row+rows, col:col+3] += sign * [(x, y, z) x] (its first ``rows`` rows), in
    the units of (x, y, z)."""
    F[b, row + 0, col + 1] += -sign * z
    F[b, row + 0, col + 2] += sign * y
    F[b, row + 1, col + 0] += sign * z
    F[b, row + 1, col + 2] += -sign * x
    if rows > 2:
        F[b, row + 2, col + 0] += -sign * y
        F[b, row + 2, col + 1] += sign * x


def misalignment_matrix(m6):
    """The off-diagonal matrix N (B, 3, 3) of the six elements (B, 6) in the order
    (xy, xz, yx, yz, zx, zy) of the state block ``mg``."""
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


class SamplingError:
    """Variance (B, 3) per body axis, over the IMU steps since the last reset, of what
    integrating sampled rates misses between samples: the trapezoidal rule's error over a
    step of dt, e = dt^3 x'' / 12, with x'' the second difference of the samples over dt^2,
    so e = dt (x_k - 2 x_k-1 + x_k-2) / 12 for the angle (x = rate, rad/s) and the velocity
    (x = specific force, m/s^2). The errors of a sustained manoeuvre keep their sign and add
    up, those of noise do not: the variance is the larger of (sum e)^2 and sum e^2. The
    rates are the increments over their step, so a step of another length (a bridged gap,
    jitter) adds nothing where the rates hold. Small at high IMU rates in smooth motion, it
    dominates a 10 Hz IMU's manoeuvres."""

    def __init__(self, batch: int):
        self._sum = np.zeros((batch, 6))           # sum of 12 e
        self._sum_sq = np.zeros((batch, 6))        # sum of (12 e)^2
        self._x1 = self._x2 = None                 # the last two steps' rates (B, 6)

    def push(self, dtheta_b_rad, dv_b_mps, dt_s: float) -> None:
        """One IMU step's increments (B, 3) rad and m/s over ``dt_s``."""
        x = np.concatenate((dtheta_b_rad, dv_b_mps), axis=-1) * (1.0 / dt_s)
        if self._x2 is not None:
            e = (x - 2.0 * self._x1 + self._x2) * dt_s
            self._sum += e
            self._sum_sq += e * e
        self._x1, self._x2 = x, self._x1

    def peek(self):
        """(var_theta rad^2, var_v (m/s)^2), each (B, 3), since the last reset."""
        v = np.maximum(self._sum * self._sum, self._sum_sq) / 144.0
        return v[:, :3], v[:, 3:]

    def reset(self) -> None:
        self._sum[:] = 0.0
        self._sum_sq[:] = 0.0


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
