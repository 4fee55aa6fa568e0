"""Alignment in motion without a compass: a tilt filter that levels while moving, and a
Gaussian-sum yaw estimator on GNSS velocity (the method of ArduPilot's and PX4's EKF-GSF,
written anew here; docs/error_model.md "Alignment in motion").

Tilt filter (:class:`TiltFilter`): a complementary filter on ``q_nb`` driven by the gyros,
its down axis pulled towards the measured gravity direction. The accelerometer measures
``f_b = a_b - g_b``; with the vehicle's own acceleration ``a_b`` removed, ``-(f_b - a_b)``
points down. A vehicle that moves along its body x axis (ground vehicles, fixed wings:
``forward_motion``) has ``a_b = (dV/dt, V w_z, -V w_y)`` for the speed ``V`` (GNSS) and
the body rate ``w``; for others ``a_b`` is taken as zero. The correction rate is
``k (d_meas x d_pred)`` (body, rad/s) with ``d_pred`` the estimated down axis in body
axes, ``k = 1 / tilt_tau_s`` attenuated as ``|f|`` departs from ``g`` (a manoeuvre the
model does not explain); its slow integral estimates the gyro bias. Its yaw is whatever
the gyros integrate to: the yaw estimator supplies the heading.

Yaw estimator (:class:`YawGsf`): ``M`` hypotheses of the heading, each a 3-state EKF
``x_k = [v_N, v_E, psi_k]`` (m/s, m/s, rad). Hypothesis ``k`` holds the attitude
``C_k = Rz(psi_k - psi_t) C_t`` (``C_t``, ``psi_t``: the tilt filter's attitude and yaw),
so the hypotheses share the tilt and differ only by a rotation about the down axis.
Prediction over an IMU interval, with ``dv_t`` the horizontal part of ``C_t dv_b``::

    dv_k = Rz(psi_k - psi_t) dv_t,   v_k += dv_k,
    F = [[1, 0, -dv_k,E], [0, 1, dv_k,N], [0, 0, 1]],   P = F P F^T + diag(q_v, q_v, q_psi) dt

(``q_v``, ``q_psi``: the velocity and yaw random-walk PSDs). A GNSS velocity ``z``
(north, east) with variance ``r`` updates each hypothesis as a direct observation of its
velocity (``H = [I 0]``, innovation clipped at 5 sigma); its weight is multiplied by the
innovation's Gaussian density ``N(y; 0, S)`` and the weights renormalized. The estimate is
the weighted circular mean ``psi`` with variance ``sum_k w_k (P_k,psi + wrap(psi_k -
psi)^2)``: once that is below ``handover_sigma_deg`` one hypothesis (or a close group)
dominates and the heading is handed over with its sigma.

Pure: numpy, no I/O, no clock; one vehicle.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..configschema import param
from ..nav.alignment import level
from ..nav.attitude import (cross, euler_to_quat, quat_mul, quat_normalize, quat_rotate,
                            quat_to_dcm, rotvec_to_quat, wrap_pi)
from ..nav.earth import G0_MPS2

INNOVATION_CLIP_SIGMAS = 5.0
MIN_WEIGHT = 1e-5
GYRO_BIAS_LIMIT_RADPS = 0.05      # the tilt filter's bias estimate is clipped to this
BIAS_LEARN_MAX_RATE_RADPS = np.radians(10.0)   # the bias is learnt only below this spin


@dataclass(frozen=True)
class YawGsfConfig:
    """The in-motion alignment: tilt filter and Gaussian-sum yaw estimator."""

    models: int = param(5, min=3, max=32, doc="yaw hypotheses, evenly spread at the start")
    handover_sigma_deg: float = param(10.0, min=0.5, max=60.0, unit="deg",
                                      doc="the heading is handed to the navigation filter "
                                          "once the estimator's 1-sigma is below this")
    min_updates: int = param(10, min=1, doc="GNSS velocity updates before a hand-over")
    min_speed_mps: float = param(1.0, min=0.0, unit="m/s",
                                 doc="the yaw estimator starts at the first GNSS fix this "
                                     "fast (horizontal)")
    vel_rw_mps_per_sqrt_s: float = param(
        0.5, min=0.001, unit="m/s/sqrt(s)",
        doc="velocity random walk of the hypotheses: the horizontal acceleration they "
            "cannot predict (tilt error x g, vibration, unmodelled motion)")
    yaw_rw_rad_per_sqrt_s: float = param(
        0.02, min=0.0, unit="rad/sqrt(s)",
        doc="yaw random walk of the hypotheses (gyro bias and noise about the down axis)")
    vel_sigma_floor_mps: float = param(0.2, min=0.01, unit="m/s",
                                       doc="least GNSS velocity sigma the estimator uses")
    tilt_tau_s: float = param(5.0, min=0.1, max=100.0, unit="s",
                              doc="time constant of the tilt filter's pull to gravity")
    level_s: float = param(10.0, min=0.0, max=300.0, unit="s",
                           doc="the tilt filter runs this long before its tilt is used")
    tilt_sigma_deg: float = param(3.0, min=0.1, max=45.0, unit="deg",
                                  doc="1-sigma of the tilt handed over from the tilt filter")
    forward_motion: bool = param(True, doc="the vehicle moves along its body x axis (ground "
                                           "vehicle, fixed wing): its centripetal and "
                                           "along-track acceleration is removed from the "
                                           "accelerometer when levelling")


def yaw_of(q_nb) -> float:
    """Yaw (rad) of q_nb, read from C_nb's first column (defined at any pitch below 90 deg)."""
    w, x, y, z = q_nb
    return float(np.arctan2(2.0 * (x * y + w * z), w * w + x * x - y * y - z * z))


def yaw_rotation(psi_rad: float):
    """Quaternion of a rotation by ``psi_rad`` about the navigation frame's down axis."""
    return np.array([np.cos(0.5 * psi_rad), 0.0, 0.0, np.sin(0.5 * psi_rad)])


class TiltFilter:
    """Levelling, at rest or in motion: see the module docstring."""

    def __init__(self, cfg: YawGsfConfig, q_nb=None, gyro_bias_b_radps=None):
        """``q_nb``: a starting attitude (e.g. a static levelling); None: levelled from the
        first accelerometer sample, yaw 0. ``gyro_bias_b_radps``: a known gyro bias."""
        self.cfg = cfg
        self.q_nb = None if q_nb is None else quat_normalize(np.asarray(q_nb, float))
        self.gyro_bias_b_radps = (np.zeros(3) if gyro_bias_b_radps is None
                                  else np.asarray(gyro_bias_b_radps, float).copy())
        self.t_run_s = 0.0 if q_nb is None else cfg.level_s   # a given attitude is levelled
        self._f_lp = None

    @property
    def levelled(self) -> bool:
        """Whether the tilt has settled (run ``level_s``)."""
        return self.q_nb is not None and self.t_run_s >= self.cfg.level_s

    def push(self, dtheta_b_rad, dv_b_mps, dt_s: float, speed_mps: float | None = None,
             dspeed_mps2: float = 0.0):
        """One IMU interval; returns the rotation increment applied (body, rad) or None
        before the first attitude. ``speed_mps``/``dspeed_mps2``: the GNSS speed and its
        rate, for the forward-motion acceleration model (None: no model)."""
        f = np.asarray(dv_b_mps, float) / dt_s
        if self.q_nb is None:
            self.q_nb = _level_quat(f)
            self._f_lp = f
            return None
        w = np.asarray(dtheta_b_rad, float) / dt_s - self.gyro_bias_b_radps
        if self.cfg.forward_motion and speed_mps is not None:   # -g_b and what is not gravity
            f = f - (dspeed_mps2, speed_mps * w[2], -speed_mps * w[1])
        a = min(10.0 * dt_s / self.cfg.tilt_tau_s, 1.0)       # low-pass against vibration
        self._f_lp = f if self._f_lp is None else self._f_lp + a * (f - self._f_lp)
        up = self._f_lp
        norm = float(np.linalg.norm(up))
        corr = np.zeros(3)
        if norm > 0.5 * G0_MPS2:
            dev = abs(norm - G0_MPS2) / G0_MPS2
            gain = (1.0 - min(2.0 * dev, 1.0)) ** 2 / self.cfg.tilt_tau_s
            d_pred = quat_to_dcm(self.q_nb)[2]                 # down axis in body axes
            corr = gain * cross(-up / norm, d_pred)
            if np.linalg.norm(w) < BIAS_LEARN_MAX_RATE_RADPS:
                k_bias = 0.1 / self.cfg.tilt_tau_s
                self.gyro_bias_b_radps = np.clip(self.gyro_bias_b_radps - k_bias * corr * dt_s,
                                                 -GYRO_BIAS_LIMIT_RADPS, GYRO_BIAS_LIMIT_RADPS)
        dth = (w + corr) * dt_s
        self.q_nb = quat_normalize(quat_mul(self.q_nb, rotvec_to_quat(dth)))
        self.t_run_s += dt_s
        return dth


def _level_quat(f_b_mps2):
    """q_nb levelled from one specific force (yaw 0)."""
    roll, pitch = level(f_b_mps2)
    return euler_to_quat(np.array([float(roll), float(pitch), 0.0]))


class YawGsf:
    """The bank of yaw hypotheses beside a :class:`TiltFilter` (module docstring)."""

    def __init__(self, cfg: YawGsfConfig, tilt: TiltFilter):
        self.cfg = cfg
        self.tilt = tilt
        M = cfg.models
        self.x = np.zeros((M, 3))           # v_N, v_E (m/s), psi (rad) per hypothesis
        self.P = np.zeros((M, 3, 3))
        self.w = np.full(M, 1.0 / M)
        self.running = False
        self.updates = 0
        self.resets = 0

    def start(self, v_ne_mps, sigma_mps: float) -> None:
        """(Re)start the bank at a GNSS velocity: hypotheses evenly spread over the circle,
        equal weights."""
        M = self.cfg.models
        step = 2.0 * np.pi / M
        self.x[:, 0], self.x[:, 1] = v_ne_mps[0], v_ne_mps[1]
        self.x[:, 2] = -np.pi + step * (np.arange(M) + 0.5)
        s2 = max(sigma_mps, self.cfg.vel_sigma_floor_mps) ** 2
        self.P[:] = np.diag([s2, s2, (0.5 * step) ** 2])
        self.w[:] = 1.0 / M
        self.running = True
        self.updates = 0

    def push_imu(self, dtheta_b_rad, dv_b_mps, dt_s: float, speed_mps=None,
                 dspeed_mps2: float = 0.0) -> None:
        """One IMU interval: the tilt filter, then the hypotheses' prediction."""
        q0 = self.tilt.q_nb
        dth = self.tilt.push(dtheta_b_rad, dv_b_mps, dt_s, speed_mps, dspeed_mps2)
        if dth is None or not self.running:
            return
        q_mid = quat_normalize(quat_mul(q0, rotvec_to_quat(0.5 * dth)))
        dv_n = quat_rotate(q_mid, np.asarray(dv_b_mps, float))
        d_psi = self.x[:, 2] - yaw_of(q0)
        c, s = np.cos(d_psi), np.sin(d_psi)
        dvn = c * dv_n[0] - s * dv_n[1]
        dve = s * dv_n[0] + c * dv_n[1]
        # P = F P F^T + Q with F = I + e_v (0, 0, .) couplings: written out for speed
        P = self.P
        p02, p12, p22 = P[:, 0, 2].copy(), P[:, 1, 2].copy(), P[:, 2, 2].copy()
        P[:, 0, 0] += -2.0 * dve * p02 + dve * dve * p22
        P[:, 1, 1] += 2.0 * dvn * p12 + dvn * dvn * p22
        P[:, 0, 1] += dvn * p02 - dve * p12 - dve * dvn * p22
        P[:, 1, 0] = P[:, 0, 1]
        P[:, 0, 2] = P[:, 2, 0] = p02 - dve * p22
        P[:, 1, 2] = P[:, 2, 1] = p12 + dvn * p22
        qv = self.cfg.vel_rw_mps_per_sqrt_s ** 2 * dt_s
        P[:, 0, 0] += qv
        P[:, 1, 1] += qv
        P[:, 2, 2] += self.cfg.yaw_rw_rad_per_sqrt_s ** 2 * dt_s
        self.x[:, 0] += dvn
        self.x[:, 1] += dve
        # the hypotheses' yaws follow the tilt filter's (they share its gyro integration)
        self.x[:, 2] = wrap_pi(self.x[:, 2] + yaw_of(self.tilt.q_nb) - yaw_of(q0))

    def push_velocity(self, v_ne_mps, sigma_mps: float) -> None:
        """One GNSS velocity (north, east m/s; 1-sigma per axis m/s): starts the bank at
        the first one at ``min_speed_mps``, else updates every hypothesis and its weight."""
        if not self.running:
            if self.tilt.q_nb is not None and np.hypot(*v_ne_mps[:2]) >= self.cfg.min_speed_mps:
                self.start(v_ne_mps, sigma_mps)
            return
        r = max(sigma_mps, self.cfg.vel_sigma_floor_mps) ** 2
        P = self.P
        y = self.x[:, :2] - np.asarray(v_ne_mps[:2], float)[None, :]        # (M, 2)
        S = P[:, :2, :2] + r * np.eye(2)
        det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
        S_inv = np.stack([np.stack([S[:, 1, 1], -S[:, 0, 1]], -1),
                          np.stack([-S[:, 1, 0], S[:, 0, 0]], -1)], -2) / det[:, None, None]
        nis = np.einsum("mi,mij,mj->m", y, S_inv, y)
        K = P[:, :, :2] @ S_inv                                             # (M, 3, 2)
        clip = np.where(nis > INNOVATION_CLIP_SIGMAS ** 2,
                        np.sqrt(INNOVATION_CLIP_SIGMAS ** 2 / np.maximum(nis, 1e-12)), 1.0)
        self.x -= np.einsum("mij,mj->mi", K, y) * clip[:, None]
        self.x[:, 2] = wrap_pi(self.x[:, 2])
        self.P = P - K @ S @ np.swapaxes(K, -1, -2)
        self.P = 0.5 * (self.P + np.swapaxes(self.P, -1, -2))
        idx = np.arange(3)
        self.P[:, idx, idx] = np.maximum(self.P[:, idx, idx], 1e-8)
        density = np.exp(-0.5 * nis) / (2.0 * np.pi * np.sqrt(det))
        w = self.w * density
        if not np.isfinite(w).all() or w.sum() <= 0.0 or (w < MIN_WEIGHT * w.sum()).all():
            self.resets += 1                 # every hypothesis collapsed: start again here
            self.start(v_ne_mps, sigma_mps)
            return
        w = np.maximum(w / w.sum(), MIN_WEIGHT)
        self.w = w / w.sum()
        self.updates += 1

    # --- the estimate -------------------------------------------------------------------
    def yaw(self) -> tuple[float, float]:
        """(yaw rad, its 1-sigma rad): the weighted circular mean of the hypotheses and
        the spread about it; (nan, pi) before the bank runs."""
        if not self.running:
            return float("nan"), float(np.pi)
        psi = float(np.arctan2(np.sum(self.w * np.sin(self.x[:, 2])),
                               np.sum(self.w * np.cos(self.x[:, 2]))))
        d = wrap_pi(self.x[:, 2] - psi)
        return psi, float(np.sqrt(np.sum(self.w * (self.P[:, 2, 2] + d * d))))

    def converged(self) -> bool:
        """Whether the heading can be handed over (see the module docstring)."""
        return (self.running and self.tilt.levelled and self.updates >= self.cfg.min_updates
                and self.yaw()[1] < np.radians(self.cfg.handover_sigma_deg))

    def attitude(self):
        """q_nb of the estimate: the tilt filter's attitude turned to the estimated yaw."""
        q = self.tilt.q_nb
        return quat_normalize(quat_mul(yaw_rotation(self.yaw()[0] - yaw_of(q)), q))

    def velocity_ne(self):
        """The weighted mean of the hypotheses' horizontal velocities (m/s)."""
        return self.w @ self.x[:, :2]
