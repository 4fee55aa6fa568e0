"""Initial alignment: levelling from accelerometers, gyrocompassing, heading from GNSS."""
from __future__ import annotations

import numpy as np

from .attitude import euler_to_dcm


def level(f_b_mps2):
    """Roll and pitch (rad) from the mean specific force of a stationary IMU (B, 3):
    at rest f_b = -C_bn g_n, so roll = atan2(-f_y, -f_z), pitch = atan2(f_x, |f_yz|)."""
    f = np.asarray(f_b_mps2, dtype=float)
    roll = np.arctan2(-f[..., 1], -f[..., 2])
    pitch = np.arctan2(f[..., 0], np.hypot(f[..., 1], f[..., 2]))
    return roll, pitch


def gyrocompass(f_b_mps2, omega_b_radps):
    """Heading (rad) from the mean gyro output of a stationary IMU: the Earth rate
    levelled into a heading-free frame points north, yaw = atan2(-w_y', w_x')."""
    roll, pitch = level(f_b_mps2)
    zero = np.zeros_like(roll)
    C_lb = euler_to_dcm(np.stack([roll, pitch, zero], axis=-1))   # body -> levelled
    w_l = np.einsum("...ij,...j->...i", C_lb, omega_b_radps)
    return np.arctan2(-w_l[..., 1], w_l[..., 0])


def heading_from_velocity(v_n_mps, min_speed_mps: float = 5.0):
    """Heading (rad) from a horizontal NED velocity, NaN below ``min_speed_mps``
    (in-motion alignment assuming negligible sideslip and wind)."""
    v = np.asarray(v_n_mps, dtype=float)
    speed = np.hypot(v[..., 0], v[..., 1])
    return np.where(speed >= min_speed_mps, np.arctan2(v[..., 1], v[..., 0]), np.nan)
