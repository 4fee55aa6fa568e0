"""Stationary on the ground: zero-velocity and zero-rate updates (issue 17: a landed copter's
free-inertial solution drifted by hundreds of metres a minute in a GNSS outage).

Stationary is judged from the raw IMU over a window (``window_s``): the largest body rate
below ``max_rate_dps`` and every specific-force magnitude within ``max_accel_dev_mps2`` of
the window's mean -- and on the ground: the INS height within ``max_height_m`` of the
ground height (aiding.ground; unknown after an alignment in motion: never on the ground).
An IMU alone cannot tell standing from steady cruise or a still hover, where |f| = g and
the rates vanish too. The height is judged while it is aided (GNSS or
the barometer) and the decision kept while it is not.

Measurements over a stationary window (compensated increments, the INS at its middle):

    zero velocity:  z = v^_n - 0              = dv + noise            H: dv -> I
    zero rate:      z = C_bn^ w_ie_n - w_c,b  = -x_bg + noise         H: bg -> -I

(w_c = w_raw - b^ = w_true + x_bg with x_bg = b - b^; the earth rate seen by the body is
the true rate of a vehicle at rest; the attitude error's effect on it, |w_ie| |psi|, is
below 1e-6 rad/s and left out.)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..configschema import param
from ..nav.attitude import quat_to_dcm
from ..nav.earth import omega_ie_n


@dataclass(frozen=True)
class ZuptConfig:
    """Stationary detection and the zero-velocity / zero-rate updates."""

    enabled: bool = param(False, doc="fuse zero velocity and zero rate while stationary on "
                                     "the ground")
    window_s: float = param(0.25, min=0.05, max=10.0, unit="s",
                            doc="detection window; one update each (SITL's landed copter: "
                                "1 s windows drifted 3.9 m in a minute, 0.25 s 0.75 m)")
    max_rate_dps: float = param(0.5, min=0.001, max=10.0, unit="deg/s",
                                doc="stationary: largest body rate in the window")
    max_accel_dev_mps2: float = param(0.15, min=0.001, max=5.0, unit="m/s^2",
                                      doc="stationary: largest | |f| - mean |f| | in the window")
    max_height_m: float = param(1.0, min=0.0, max=100.0, unit="m",
                                doc="on the ground: within this of the ground height")
    velocity_sigma_mps: float = param(0.01, min=0.0001, max=10.0, unit="m/s",
                                      doc="1 sigma of the zero velocity (a vehicle on its "
                                          "legs rocks a little)")
    rate_sigma_dps: float = param(0.1, min=0.00001, max=10.0, unit="deg/s",
                                  doc="1 sigma of the window's mean rate about zero (its "
                                      "noise: ARW / sqrt(window); ArduCopter SITL landed: "
                                      "0.01 and 0.03 gave a windowed NIS 4.5x the expected; "
                                      "its single samples reach 0.1-0.5 deg/s)")
    zero_rate: bool = param(True, doc="also the zero-rate update (the gyro biases)")


def zero_velocity_measurement(nav, layout, t_s: float, cfg: ZuptConfig):
    """(innovation (B,3), H (B,3,n), R (B,3,3)) of v_n = 0 at ``t_s``."""
    v_n, _, _ = nav.history_at(np.full(nav.B, t_s))
    H = np.zeros((nav.B, 3, layout.n))
    H[:, :, layout["dv"]] = np.eye(3)
    R = np.broadcast_to(np.eye(3) * cfg.velocity_sigma_mps ** 2, (nav.B, 3, 3))
    return np.asarray(v_n, float), H, R


def zero_rate_measurement(nav, layout, t_s: float, omega_c_b, cfg: ZuptConfig):
    """(innovation (B,3), H (B,3,n), R (B,3,3)) of the compensated mean body rate
    ``omega_c_b`` (B,3) rad/s of a vehicle at rest (it sees the earth rate only)."""
    _, _, _, q = nav.history_at(np.full(nav.B, t_s), with_attitude=True)
    lat, _, _ = nav.position_at(np.full(nav.B, t_s))
    C_bn = np.swapaxes(quat_to_dcm(q), -1, -2)
    w_ie_b = np.einsum("bij,bj->bi", C_bn, omega_ie_n(lat))
    z = w_ie_b - np.asarray(omega_c_b, float)
    H = np.zeros((nav.B, 3, layout.n))
    H[:, :, layout["bg"]] = -np.eye(3)
    R = np.broadcast_to(np.eye(3) * np.radians(cfg.rate_sigma_dps) ** 2, (nav.B, 3, 3))
    return z, H, R


class ZuptControl:
    """Windows of the raw IMU increments; an update pair each stationary window on the
    ground."""

    def __init__(self, cfg: ZuptConfig, ground):
        self.cfg = cfg
        self.ground = ground          # a GroundHeight
        self.on_ground = True         # until judged (aided), as aligned; kept while unaided
        self.updates = 0
        self.stationary_windows = 0
        self._reset()

    def _reset(self):
        self._dth = np.zeros(3)
        self._dv = np.zeros(3)
        self._t = 0.0
        self._rate_max = 0.0
        self._f_min, self._f_max = np.inf, -np.inf

    def push(self, filt, dtheta_b_rad, dv_b_mps, dt_s: float, height_aided: bool) -> bool:
        """One IMU interval ending at ``filt.t_s`` (raw increments); whether an update ran."""
        if height_aided:
            self.on_ground = abs(float(filt.ins.state.h_m[0]) - self.ground.h_m) <= self.cfg.max_height_m
        self._dth += dtheta_b_rad
        self._dv += dv_b_mps
        self._t += dt_s
        self._rate_max = max(self._rate_max, float(np.linalg.norm(dtheta_b_rad)) / dt_s)
        f = float(np.linalg.norm(dv_b_mps)) / dt_s
        self._f_min, self._f_max = min(self._f_min, f), max(self._f_max, f)
        if self._t < self.cfg.window_s - 1e-9:
            return False
        T, dth, dv = self._t, self._dth, self._dv
        f_mean = float(np.linalg.norm(dv)) / T
        still = (self._rate_max <= np.radians(self.cfg.max_rate_dps)
                 and max(self._f_max - f_mean, f_mean - self._f_min) <= self.cfg.max_accel_dev_mps2)
        self._reset()
        if not (still and self.on_ground):
            return False
        self.stationary_windows += 1
        t_mid = filt.t_s - 0.5 * T
        z, H, R = zero_velocity_measurement(filt, filt.layout, t_mid, self.cfg)
        ok = bool(filt.apply_update("zupt", z, H, R).accepted[0])
        if self.cfg.zero_rate and "bg" in filt.layout:
            dth_c, _ = filt.compensate(dth[None], dv[None], T)
            z, H, R = zero_rate_measurement(filt, filt.layout, t_mid, dth_c / T, self.cfg)
            filt.apply_update("zero_rate", z, H, R)
        self.updates += 1
        return ok
