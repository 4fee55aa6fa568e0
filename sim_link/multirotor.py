"""Truth of a multirotor in a constant wind, whose accelerometer sees the rotor drag
(docs/drag.md): thrust along body -z, and in the body x-y plane only the drag

    f_b,xy = -diag(mu) [C_bn (v_n - w_n)]_xy.

The plan gives the NED velocity (smooth-step ramps per axis) and the heading (ramps of the
yaw rate); the attitude is the one that makes the specific force the navigation equation
asks for, f_n = dv_n/dt + (2 omega_ie + omega_en) x v_n - g_n, equal to thrust plus drag:
solved per time by a fixed-point iteration on the thrust axis (the drag is a small part
of f, so it contracts by about |D| / |f| per step). The Euler rates are central
differences of the solved attitude. Everything else (position, increments) is the
fixed-wing :class:`~sim_link.trajectory.Trajectory`'s."""
from __future__ import annotations

import numpy as np

from kns_service.nav import earth
from kns_service.nav.attitude import cross, dcm_to_euler, matvec

from .trajectory import SmoothChannel, Trajectory

_ITERATIONS = 12          # |D| / |f| ~ 0.15: 12 steps leave ~1e-10 of the drag's effect
_RATE_STEP_S = 1e-3       # central-difference step of the Euler rates


class MultirotorTrajectory(Trajectory):
    """A multirotor flying a velocity plan in a constant horizontal wind."""

    def __init__(self, *, lat_deg: float, lon_deg: float, h_m: float, heading_deg: float,
                 duration_s: float, mu_per_s=(0.2, 0.2), wind_ne_mps=(0.0, 0.0),
                 velocity_ramps=(), yaw_rate_ramps=()):
        """``velocity_ramps``: (t0_s, duration_s, dv_n, dv_e, dv_d) m/s each, from rest;
        ``yaw_rate_ramps``: (t0_s, duration_s, d_rate_dps) each, from zero."""
        self.lat0_rad, self.lon0_rad, self.h0_m = np.radians(lat_deg), np.radians(lon_deg), h_m
        self.psi0_rad = np.radians(heading_deg)
        self.mu = np.asarray(mu_per_s, float)
        self.wind_n_mps = np.array([wind_ne_mps[0], wind_ne_mps[1], 0.0])
        self.velocity = [SmoothChannel(0.0) for _ in range(3)]
        for t0, dur, *dv in velocity_ramps:
            for ch, d in zip(self.velocity, dv):
                ch.add_ramp(t0, dur, d)
        self.yaw_rate = SmoothChannel(0.0)
        for t0, dur, d in yaw_rate_ramps:
            self.yaw_rate.add_ramp(t0, dur, np.radians(d))
        self.duration_s = float(duration_s)
        self.segment_times = [("multirotor", 0.0, self.duration_s)]
        self._g_n = earth.gravity_n(np.array([self.lat0_rad]), np.array([h_m]))[0]
        self._w_ie = earth.omega_ie_n(np.array([self.lat0_rad]))[0]
        self._integrate_position()

    def _velocity(self, t):
        ev = [ch.eval(t) for ch in self.velocity]
        return np.stack([e[0] for e in ev], -1), np.stack([e[1] for e in ev], -1)

    def _attitude(self, t, v, a):
        """C_nb (T, 3, 3) at times t (s) with the NED velocity v (m/s) and its rate a
        (m/s^2) there: thrust along -z_b, drag in the x-y plane."""
        lat, h = np.full(t.shape, self.lat0_rad), np.full(t.shape, self.h0_m)
        w_en = earth.omega_en_n(lat, h, v)
        f_n = a + cross(2.0 * self._w_ie + w_en, v) - self._g_n
        psi = self.psi0_rad + self.yaw_rate.eval(t)[3]
        heading = np.stack([np.cos(psi), np.sin(psi), np.zeros_like(psi)], -1)
        v_rel = v - self.wind_n_mps
        drag_n = np.zeros_like(f_n)
        for _ in range(_ITERATIONS):
            z_b = -(f_n - drag_n)
            z_b /= np.linalg.norm(z_b, axis=-1, keepdims=True)
            x_b = heading - np.sum(heading * z_b, -1, keepdims=True) * z_b
            x_b /= np.linalg.norm(x_b, axis=-1, keepdims=True)
            y_b = cross(z_b, x_b)
            C_nb = np.stack([x_b, y_b, z_b], axis=-1)
            v_rel_b = matvec(np.swapaxes(C_nb, -1, -2), v_rel)
            drag_b = np.zeros_like(v_rel_b)
            drag_b[..., :2] = -self.mu * v_rel_b[..., :2]
            drag_n = matvec(C_nb, drag_b)
        return C_nb

    def _kinematics(self, t):
        t = np.asarray(t, dtype=float)
        v, a = self._velocity(t)
        euler = dcm_to_euler(self._attitude(t, v, a))
        h = _RATE_STEP_S
        d = (dcm_to_euler(self._attitude(t + h, *self._velocity(t + h)))
             - dcm_to_euler(self._attitude(t - h, *self._velocity(t - h))))
        euler_rate = np.angle(np.exp(1j * d)) / (2.0 * h)          # wrapped differences
        return v, a, euler, euler_rate
