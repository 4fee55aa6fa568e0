"""GNSS position and velocity measurement models (SPEC §1.2, §1.4).

Position: z = p_INS(t) - p_GNSS(t) (NED, m) = dr - pb - pc_x - white, the INS position
taken from its history at the fix's time of validity t.
Velocity: z = v_INS(t - tau) - v_GNSS(t) with tau the current latency estimate taken from
the INS history; the residual latency d_tau, the velocity error dv(t - tau) ~= dv(t) - tau
[f_n x] psi and the GNSS systematic error give
    z = dv - tau [f_n x] psi + a_n(t - tau) d_tau - vb - white,
its R the white part plus the INS velocity noise of the last tau (the state at t holds it,
the measurement of t - tau does not; it dominates for a vibrating MEMS IMU).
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


def position_measurement(nav, layout, epoch: GnssEpoch, white_sigma_m: float,
                         use_reported_sigma: bool):
    """(innovation (B,3), H (B,3,n), R (B,3,3)) of the GNSS position.
    With shaping/bias states the white part is ``white_sigma_m``; without them the
    receiver's reported sigma is the measurement noise."""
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
    sig = np.full((B, 3), white_sigma_m)
    if use_reported_sigma and epoch.sigma_h_m is not None:
        sig = np.stack([epoch.sigma_h_m, epoch.sigma_h_m,
                        epoch.sigma_v_m if epoch.sigma_v_m is not None else 2 * epoch.sigma_h_m],
                       axis=-1)
    R = np.zeros((B, 3, 3))
    R[:, np.arange(3), np.arange(3)] = sig**2
    return z, H, R


def velocity_measurement(nav, layout, epoch: GnssEpoch, sigma_mps: float, vertical: bool):
    """(innovation (B,m), H (B,m,n), R (B,m,m)) of the GNSS velocity, m = 3 or 2. With a
    systematic-error state the white part is ``sigma_mps``; without it the receiver's
    reported sigma (when there is one) is the measurement noise."""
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
    use_reported = "gnss_vb" not in layout and epoch.sigma_vel_mps is not None
    sig = epoch.sigma_vel_mps if use_reported else np.full(B, sigma_mps)
    R = np.zeros((B, m, m))
    R[:, np.arange(m), np.arange(m)] = (sig**2)[:, None] + nav.velocity_noise_over(tau)[:, axes]
    return z, H, R
