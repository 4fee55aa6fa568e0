"""The autopilot's yaw (MAVLink ATTITUDE: its compass-aided estimate) as a heading
measurement with its own sigma (issue 17: a copter has no heading from GNSS velocity
while it hovers, and its INS heading drifts in a GNSS outage).

With C = C_nb^ the INS attitude and yaw(C) = atan2(C_10, C_00), a rotation delta (rad, NED)
of the INS frame, C' = (I + [delta x]) C, changes the yaw by

    d yaw / d delta = ( -C_00 C_20 / s, -C_10 C_20 / s, 1 ),   s = C_00^2 + C_10^2

(the horizontal terms vanish when level). The filter's attitude error psi is defined by
C_true = exp([psi x]) C_est, so C_est = (I - [psi x]) C_true. The autopilot's yaw is the
true heading plus a bias b (its compass's residual deviation and declination, its own
filter's lag: correlated over minutes, a random-walk state ``heading_bias``, rad) plus
white noise, so with b^ the estimate and x_b = b - b^

    z = yaw^ - (yaw_meas - b^) (wrapped to +-pi) = -(d yaw / d delta) psi - x_b + noise.

While GNSS observes the heading (accelerations, turns) the bias is learnt; in a GNSS
outage the measurement holds the INS heading's drift (the gyro's) without pulling the
heading onto the autopilot's biased yaw.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..configschema import param
from ..nav.attitude import quat_to_dcm


@dataclass(frozen=True)
class HeadingConfig:
    """The filter's belief about the autopilot's yaw as a heading measurement."""

    enabled: bool = param(False, doc="fuse the autopilot's yaw (ATTITUDE) as a heading "
                                     "measurement (the FC link must take 'attitude')")
    sigma_deg: float = param(3.0, min=0.01, max=90.0, unit="deg",
                             doc="1 sigma of the autopilot's yaw, less its bias, about the true "
                                 "heading, taken as white at min_interval_s (its filter's "
                                 "lag in turns, the ATTITUDE's stamping)")
    bias_sigma_deg: float = param(3.0, min=0.0, max=180.0, unit="deg",
                                  doc="initial 1 sigma of the bias of the autopilot's yaw "
                                      "(compass deviation, declination, its filter's lag); "
                                      "adds the heading_bias state")
    bias_psd_rad2ps: float = param(1e-6, min=0.0, max=1.0, unit="rad^2/s",
                                   doc="random walk of that bias (about 1 deg in 5 min)")
    min_interval_s: float = param(1.0, min=0.0, max=60.0, unit="s",
                                  doc="fuse at most one yaw per interval (its errors are not "
                                      "white: more often only fakes confidence)")
    max_tilt_deg: float = param(30.0, min=1.0, max=80.0, unit="deg",
                                doc="no update beyond this tilt (yaw ill-defined)")


def yaw_of(C_nb: np.ndarray) -> np.ndarray:
    """Yaw (rad) of body-to-NED DCMs (..., 3, 3)."""
    return np.arctan2(C_nb[..., 1, 0], C_nb[..., 0, 0])


def yaw_jacobian(C_nb: np.ndarray) -> np.ndarray:
    """d yaw / d delta (..., 3) for a rotation delta of the INS frame (see the module)."""
    c00, c10, c20 = C_nb[..., 0, 0], C_nb[..., 1, 0], C_nb[..., 2, 0]
    s = c00 ** 2 + c10 ** 2
    return np.stack([-c00 * c20 / s, -c10 * c20 / s, np.ones_like(s)], axis=-1)


def heading_measurement(nav, layout, t_s: float, yaw_meas_rad, cfg: HeadingConfig):
    """(innovation (B,1), H (B,1,n), R (B,1,1)) of the autopilot's yaw valid at ``t_s``,
    against the INS attitude interpolated from its history at that time."""
    _, _, _, q = nav.history_at(np.full(nav.B, t_s), with_attitude=True)
    C = quat_to_dcm(q)
    b = nav.est.extra["heading_bias"][:, 0]
    z = np.angle(np.exp(1j * (yaw_of(C) - (np.asarray(yaw_meas_rad, float) - b))))[:, None]
    H = np.zeros((nav.B, 1, layout.n))
    H[:, 0, layout["psi"]] = -yaw_jacobian(C)
    H[:, 0, layout["heading_bias"]] = -1.0
    R = np.full((nav.B, 1, 1), np.radians(cfg.sigma_deg) ** 2)
    return z, H, R


class HeadingControl:
    """When to fuse the autopilot's yaw: at most once per ``min_interval_s``, level enough,
    and only once the INS heading is initialised (not while it waits for GNSS motion)."""

    def __init__(self, cfg: HeadingConfig):
        self.cfg = cfg
        self.last_t_s = -np.inf
        self.updates = 0
        self.accepted = 0

    def push(self, filt, t_s: float, roll_rad: float, pitch_rad: float, yaw_rad: float) -> bool:
        """One ATTITUDE at fusion time ``t_s``; whether a heading update was fused."""
        if t_s - self.last_t_s < self.cfg.min_interval_s:
            return False
        tilt = np.arccos(np.clip(np.cos(roll_rad) * np.cos(pitch_rad), -1.0, 1.0))
        if tilt > np.radians(self.cfg.max_tilt_deg):
            return False
        self.last_t_s = t_s
        z, H, R = heading_measurement(filt, filt.layout, t_s, np.array([yaw_rad]), self.cfg)
        self.updates += 1
        ok = bool(filt.apply_update("heading", z, H, R).accepted[0])
        self.accepted += ok
        return ok
