"""GNSS position and velocity measurement models (SPEC §1.2, §1.4).

Position: z = p_INS(t) - p_GNSS(t) (NED, m) = dr - pb - pc_x - white, the INS position
taken from its history at the fix's time of validity t.
Velocity: z = v_INS(t - tau) - v_GNSS(t) with tau the current latency estimate taken from
the INS history; the residual latency d_tau, the velocity error dv(t - tau) ~= dv(t) - tau
[f_n x] psi and the GNSS systematic error give
    z = dv - tau [f_n x] psi + a_n(t - tau) d_tau - vb - white,
its R the white part plus the INS velocity noise of the last tau (the state at t holds it,
the measurement of t - tau does not; it dominates for a vibrating MEMS IMU).

The receiver's reported accuracy sets R in every configuration: it is the total 1-sigma
of the fix, so the white part is what the modelled systematic and correlated error states
(their configured sigmas) leave of it, never less than the configured white sigma
(docs/config.md "GNSS accuracy").
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..nav import earth
from ..nav.attitude import skew


@dataclass
class GnssEpoch:
    """One GNSS epoch for B realizations (arrays (B,) / (B, 3)); sigmas as reported."""

    t_s: float
    lat_rad: np.ndarray
    lon_rad: np.ndarray
    h_m: np.ndarray
    v_n_mps: np.ndarray
    valid: np.ndarray
    sigma_h_m: np.ndarray | None = None
    sigma_v_m: np.ndarray | None = None
    sigma_vel_mps: np.ndarray | None = None
    has_vertical_velocity: bool = True


def _raised(floor, reported, modelled_var):
    """1-sigma white noise (B, k): ``floor`` (the configuration's), raised where the
    receiver reports a larger total 1-sigma (``reported`` (B,) or None; NaN = none) than
    the modelled errors of variance ``modelled_var`` (k,) and the floor together cover:
    sqrt(max(floor^2, reported^2 - modelled_var))."""
    modelled_var = np.asarray(modelled_var, float)
    floor2 = np.broadcast_to(np.asarray(floor, float) ** 2, modelled_var.shape)
    if reported is None:
        return np.sqrt(floor2)[None, :]
    rep = np.asarray(reported, float)[:, None]
    deficit = np.where(np.isfinite(rep), rep * rep - modelled_var[None, :], 0.0)
    return np.sqrt(np.maximum(floor2[None, :], deficit))


def position_white_sigma_m(nav, layout, epoch: GnssEpoch, floor_m: float):
    """White position noise, 1-sigma (B, 3) NED m: the receiver's reported accuracy
    (horizontal per axis, vertical; a vertical of twice the horizontal when only that
    is reported) less what the systematic and correlated error states model (their
    configured sigmas), ``floor_m`` at least."""
    m = nav.cfg.model
    var = np.zeros(3)
    if "gnss_pb" in layout:
        var += np.array([m.gnss_pos_sys_h_sigma_m, m.gnss_pos_sys_h_sigma_m,
                         m.gnss_pos_sys_v_sigma_m]) ** 2
    if "gnss_pc" in layout:
        var += m.gnss_pos_corr_sigma_m ** 2
    h = _raised(floor_m, epoch.sigma_h_m, var[:2])
    sv = epoch.sigma_v_m
    if sv is None and epoch.sigma_h_m is not None:
        sv = 2.0 * np.asarray(epoch.sigma_h_m, float)
    return np.concatenate([h, _raised(floor_m, sv, var[2:])], axis=-1) * np.ones((nav.B, 1))


def velocity_white_sigma_mps(nav, layout, epoch: GnssEpoch, floor_mps: float):
    """White velocity noise, 1-sigma (B,) m/s per axis: the receiver's reported speed
    accuracy less the systematic error state's configured sigma, ``floor_mps`` at least."""
    var = [nav.cfg.model.gnss_vel_sys_sigma_mps ** 2 if "gnss_vb" in layout else 0.0]
    return _raised(floor_mps, epoch.sigma_vel_mps, var)[:, 0] * np.ones(nav.B)


def position_measurement(nav, layout, epoch: GnssEpoch, white_sigma_m: float):
    """(innovation (B,3), H (B,3,n), R (B,3,3)) of the GNSS position; the white noise
    from :func:`position_white_sigma_m` (``white_sigma_m`` its floor)."""
    lat, lon, h = nav.position_at(np.full(nav.B, epoch.t_s))    # INS at the fix's time
    z = earth.position_error_ned_m(lat, lon, h, epoch.lat_rad, epoch.lon_rad, epoch.h_m)
    B = z.shape[0]
    H = np.zeros((B, 3, layout.n))
    H[:, :, layout["dr"]] = np.eye(3)
    if "gnss_pb" in layout:
        H[:, :, layout["gnss_pb"]] = -np.eye(3)
    if "gnss_pc" in layout:
        st = layout["gnss_pc"].start
        H[:, np.arange(3), st + 2 * np.arange(3)] = -1.0
    sig = position_white_sigma_m(nav, layout, epoch, white_sigma_m)
    R = np.zeros((B, 3, 3))
    R[:, np.arange(3), np.arange(3)] = sig**2
    return z, H, R


def velocity_measurement(nav, layout, epoch: GnssEpoch, sigma_mps: float, vertical: bool):
    """(innovation (B,m), H (B,m,n), R (B,m,m)) of the GNSS velocity, m = 3 or 2; the
    white noise from :func:`velocity_white_sigma_mps` (``sigma_mps`` its floor)."""
    tau = nav.est.tau_gnss_s
    v_ins, a_n, f_n = nav.history_at(epoch.t_s - tau)
    axes = [0, 1, 2] if (vertical and epoch.has_vertical_velocity) else [0, 1]
    m = len(axes)
    z = (v_ins - epoch.v_n_mps)[:, axes]
    B = z.shape[0]
    H = np.zeros((B, m, layout.n))
    if "dv" in layout:
        H[:, :, layout["dv"]] = np.eye(3)[axes]
    else:
        H[:, :, layout["dv_h"]] = np.eye(2)[axes]
    if "psi" in layout:
        H[:, :, layout["psi"]] = -tau[:, None, None] * skew(f_n)[:, axes, :]
    if "tau_gnss" in layout:
        H[:, :, layout["tau_gnss"].start] = a_n[:, axes]
    if "gnss_vb" in layout:
        H[:, :, layout["gnss_vb"]] = -np.eye(3)[axes]
    sig = velocity_white_sigma_mps(nav, layout, epoch, sigma_mps)
    R = np.zeros((B, m, m))
    R[:, np.arange(m), np.arange(m)] = (sig**2)[:, None] + nav.velocity_noise_over(tau)[:, axes]
    return z, H, R
