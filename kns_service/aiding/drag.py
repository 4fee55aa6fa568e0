"""Multirotor rotor-drag model: the accelerometer as an air-velocity sensor (docs/drag.md).

A multirotor's thrust is along its body z axis, so the horizontal body components of its
specific force are the rotor drag, proportional to the air-relative body velocity:

    f_b,xy = -diag(mu) u - diag(k) |u| u + c + noise,    u = [C_bn (v_n - w_n)]_xy

with mu (1/s) the drag coefficient per body axis (rotor / momentum drag, linear), k (1/m)
a configured quadratic (body, parasitic) drag coefficient per axis, 0 by default (ArduCopter
SITL's quad: mu 0.26 /s, k 0.032 /m, fitted to its flight with GNSS: residual 0.03 m/s^2
against 0.13 for the linear model alone), w_n the horizontal wind (NE, m/s) and c
(m/s^2) the constant part (thrust axis vs IMU axes, body-fixed aerodynamics). The
measurement is the compensated specific force averaged over a window, against the INS
velocity and attitude at the window's middle. With the estimates (mu^, w^, c^), the
residuals x_mu = mu - mu^, x_w = w - w^, x_c = c - c^ and M = G [C_bn^]_xy with
G = d(-f)/du = diag(mu^) + diag(k) (|u| I + u u^T / |u|), z = f^ - f_meas is to first order:

    dz/d(dv)  = -M              dz/d(psi) = M [(v_n - w_n) x]
    dz/d(w)   = -M[:, NE]       dz/d(mu)  = diag(v_rel_b,xy)
    dz/d(c)   = -I              dz/d(ba)  = -I (x, y)    dz/d(sa) = -diag(f_b,xy)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..configschema import param
from ..nav.attitude import quat_to_dcm, skew
from .spoofing import level_velocity_innovation


@dataclass(frozen=True)
class DragConfig:
    """The filter's belief about a multirotor's rotor drag (off for other vehicles)."""

    enabled: bool = param(False, doc="fuse the rotor-drag model (multirotors only)")
    window_s: float = param(0.2, min=0.02, max=2.0, unit="s",
                            doc="the accelerometer is averaged over this; one update each")
    sigma_mps2: float = param(1.0, min=0.001, unit="m/s^2",
                              doc="1 sigma of the window mean about the model, per axis "
                                  "(vibration, gusts, unmodelled aerodynamics; about twice "
                                  "the scatter, which is correlated over seconds)")
    mu_per_s: tuple[float, float] = param((0.2, 0.2), min=0.0, max=5.0, unit="1/s",
                                          doc="nominal drag coefficient, body x and y")
    mu_sigma_per_s: float = param(0.1, min=0.0, unit="1/s")
    quadratic_per_m: tuple[float, float] = param((0.0, 0.0), min=0.0, max=1.0, unit="1/m",
                                                 doc="quadratic (body) drag coefficient k, "
                                                     "body x and y: f = -mu u - k |u| u "
                                                     "(not estimated)")
    offset_sigma_mps2: float = param(0.3, min=0.0, unit="m/s^2",
                                     doc="constant part c (thrust axis vs IMU axes)")
    wind_sigma_mps: float = param(3.0, min=0.0, unit="m/s", doc="initial wind, per axis")
    wind_psd_m2ps3: float = param(0.01, min=0.0, unit="(m/s)^2/s", doc="wind random walk")
    learn_max_sigma_mps: float = param(1.0, min=0.0, unit="m/s",
                                       doc="mu is corrected only while the horizontal "
                                           "velocity is known to this (1 sigma, root sum "
                                           "of north and east); beyond, considered only")
    min_height_m: float = param(1.0, min=0.0, unit="m",
                                doc="airborne (fused) while this far above the ground "
                                    "(aiding.ground: the INS height where it stood; "
                                    "unknown after an alignment in motion: airborne); "
                                    "judged only while the height is GNSS-aided")


def drag_measurement(nav, layout, t_s: float, f_b_mps2, cfg: DragConfig):
    """(innovation (B,2), H (B,2,n), R (B,2,2)) of the compensated specific force f_b
    (B, 3) m/s^2 averaged over the window centred on t_s."""
    mu = nav.est.extra["drag_mu"]
    w_n = np.zeros((nav.B, 3))
    w_n[:, :2] = nav.est.extra["wind"]
    v_n, _, _, q = nav.history_at(np.full(nav.B, t_s), with_attitude=True)
    C_bn = np.swapaxes(quat_to_dcm(q), -1, -2)
    v_rel_n = v_n - w_n
    v_rel_b = np.einsum("bij,bj->bi", C_bn, v_rel_n)
    f_xy = np.asarray(f_b_mps2, float)[:, :2]
    u = v_rel_b[:, :2]
    k = np.asarray(cfg.quadratic_per_m, float)
    speed = np.linalg.norm(u, axis=-1)
    f_hat = -mu * u - k * speed[:, None] * u + nav.est.extra["drag_c"]
    z = f_hat - f_xy
    # G = d(-f^)/du = diag(mu) + diag(k) (|u| I + u u^T / |u|)
    uu = np.einsum("bi,bj->bij", u, u) / np.maximum(speed, 1e-9)[:, None, None]
    G = (mu[:, :, None] * np.eye(2) + k[None, :, None] * (speed[:, None, None] * np.eye(2) + uu))
    M = G @ C_bn[:, :2, :]
    B, eye = nav.B, np.broadcast_to(np.eye(2), (nav.B, 2, 2))
    H = np.zeros((B, 2, layout.n))
    H[:, :, layout["dv"]] = -M
    H[:, :, layout["psi"]] = M @ skew(v_rel_n)
    H[:, :, layout["wind"]] = -M[:, :, :2]
    H[:, :, layout["drag_mu"]] = eye * v_rel_b[:, None, :2]
    H[:, :, layout["drag_c"]] = -eye
    if "ba" in layout:
        H[:, :, layout["ba"].start:layout["ba"].start + 2] = -eye
    if "sa" in layout:
        H[:, :, layout["sa"].start:layout["sa"].start + 2] = -eye * f_xy[:, None, :]
    R = np.broadcast_to(np.eye(2) * cfg.sigma_mps2**2, (B, 2, 2))
    return z, H, R


class DragControl:
    """Windows of the raw IMU increments and when to fuse them: airborne only, judged by
    the height above the ground (aiding.ground) while it is aided, kept while it is not
    (an unaided INS height drifts by metres in seconds)."""

    def __init__(self, cfg: DragConfig, ground, monitor=None):
        self.cfg = cfg
        self.monitor = monitor        # a SpoofMonitor told every drag innovation
        self.ground = ground          # a GroundHeight
        self.airborne = False
        self.updates = 0              # tried; the filter counts the gate's rejections
        self._dv = np.zeros(3)
        self._t = 0.0

    def push(self, filt, dv_b_mps, dt_s: float, height_aided: bool) -> bool:
        """One IMU interval ending at ``filt.t_s`` (raw increments); an update each full
        window while airborne. Whether an update was fused."""
        if height_aided:
            self.airborne = filt.ins.state.h_m[0] - self.ground.h_m >= self.cfg.min_height_m
        self._dv += dv_b_mps
        self._t += dt_s
        if self._t < self.cfg.window_s - 1e-9:
            return False
        t_mid, T, dv = filt.t_s - 0.5 * self._t, self._t, self._dv
        self._dv, self._t = np.zeros(3), 0.0
        if not self.airborne:
            return False
        _, dv_c = filt.compensate(np.zeros((1, 3)), dv[None], T)
        z, H, R = drag_measurement(filt, filt.layout, t_mid, dv_c / T, self.cfg)
        self.updates += 1
        frozen = self._frozen(filt)
        if self.monitor is not None:
            self._tell_monitor(filt, z, H, R, height_aided)
        return bool(filt.apply_update("drag", z, H, R, frozen=frozen).accepted[0])

    def _frozen(self, filt) -> tuple[str, ...]:
        """The blocks the update considers but does not correct: mu while the horizontal
        velocity's sigma (root sum of north and east, m/s) is above learn_max_sigma_mps.
        The model measures mu times the air velocity: with the velocity poorly known (a
        long GNSS outage) a velocity error is explained away by shrinking mu, and the drag
        then no longer holds the velocity (seen: mu_y 0.21 -> 0.01 /s, sigma 0.01)."""
        dv_ne = filt.layout["dv"].start + np.arange(2)
        sigma_v_mps = np.sqrt(filt.P[0, dv_ne, dv_ne].sum())
        return ("drag_mu",) if sigma_v_mps > self.cfg.learn_max_sigma_mps else ()

    def _tell_monitor(self, filt, z, H, R, gnss_fused: bool) -> None:
        """The drag innovation in the level frame, to the spoofing monitor's pull test."""
        lv = level_velocity_innovation(filt, z, H, R)
        if lv is not None:
            dv_l, S_l, ok = lv
            self.monitor.velocity_aid("drag", filt.t_s, dv_l, S_l, ok,
                                      np.array([gnss_fused]) & ~self.monitor.suspected)
