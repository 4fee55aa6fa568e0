"""Strapdown mechanization on delta-angle / delta-velocity increments, batched.

One step advances attitude, NED velocity and geodetic position over one IMU interval
(Savage, "Strapdown Analytics", ch. 7 and 19; Titterton & Weston §11):

* attitude: body rotation vector ``phi_b = dtheta + dtheta_prev x dtheta / 12`` (two-sample,
  previous-cycle coning correction), navigation-frame rotation ``zeta_n = (omega_ie +
  omega_en) dt`` at mid-interval, ``q_nb <- q(-zeta_n) * q_nb * q(phi_b)``;
* velocity: ``dv_b + dtheta x dv / 2`` (rotation) ``+ (dtheta_prev x dv + dv_prev x dtheta)
  / 12`` (two-sample sculling), projected with ``(I - [zeta x]/2) C_nb``; plus gravity and
  Coriolis ``g_n - (2 omega_ie + omega_en) x v_n`` at mid-interval;
* position: trapezoidal in velocity with radii at the mid-interval latitude and height.

Mid-interval quantities are extrapolated from the previous step, so the update stays
explicit and second order. A leading batch dimension runs many realizations at once.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import earth
from .attitude import cross, quat_mul, quat_normalize, quat_to_dcm, rotvec_to_quat


@dataclass
class NavState:
    """Navigation solution of one or many realizations (leading batch shape)."""

    lat_rad: np.ndarray
    lon_rad: np.ndarray
    h_m: np.ndarray
    v_n_mps: np.ndarray      # (..., 3) NED
    q_nb: np.ndarray         # (..., 4) body FRD -> NED

    @property
    def C_nb(self) -> np.ndarray:
        return quat_to_dcm(self.q_nb)

    def copy(self) -> "NavState":
        return NavState(*(np.array(x, dtype=float) for x in
                          (self.lat_rad, self.lon_rad, self.h_m, self.v_n_mps, self.q_nb)))

    @classmethod
    def broadcast(cls, state: "NavState", batch: int) -> "NavState":
        """The same state repeated over a batch of ``batch`` realizations."""
        return cls(np.full(batch, float(state.lat_rad)), np.full(batch, float(state.lon_rad)),
                   np.full(batch, float(state.h_m)),
                   np.broadcast_to(state.v_n_mps, (batch, 3)).copy(),
                   np.broadcast_to(state.q_nb, (batch, 4)).copy())


class Strapdown:
    """Strapdown integrator holding the previous increments for the two-sample corrections.

    ``coning=False`` / ``sculling=False`` switch the corrections off (for tests that show
    what they buy).
    """

    def __init__(self, state: NavState, coning: bool = True, sculling: bool = True):
        self.state = state.copy()
        self.coning = coning
        self.sculling = sculling
        self._dtheta_prev = None
        self._dv_prev = None
        self._dlat_prev = None   # last step's position/velocity change, for mid-interval
        self._dh_prev = None     # extrapolation
        self._dvn_prev = None
        self.last_dv_sf_n = None

    def reset_history(self) -> None:
        """Forget the previous interval (after a gap in the IMU stream)."""
        self._dtheta_prev = self._dv_prev = None
        self._dlat_prev = self._dh_prev = self._dvn_prev = None

    def step(self, dtheta_b_rad, dv_b_mps, dt_s) -> NavState:
        """Advance the state by one IMU interval of ``dt_s`` seconds with increments
        ``dtheta_b_rad`` (rad) and ``dv_b_mps`` (m/s) in the body frame."""
        s = self.state
        dth = np.asarray(dtheta_b_rad, dtype=float)
        dv = np.asarray(dv_b_mps, dtype=float)
        first = self._dtheta_prev is None

        phi_b = body_rotation_vector(dth, None if first or not self.coning else self._dtheta_prev)
        dv_b = dv + 0.5 * cross(dth, dv)
        if not first and self.sculling:
            dv_b = dv_b + (cross(self._dtheta_prev, dv) + cross(self._dv_prev, dth)) / 12.0

        # mid-interval position and velocity, extrapolated from the previous step
        if first:
            lat_m, h_m, v_m = s.lat_rad, s.h_m, s.v_n_mps
        else:
            lat_m = s.lat_rad + 0.5 * self._dlat_prev
            h_m = s.h_m + 0.5 * self._dh_prev
            v_m = s.v_n_mps + 0.5 * self._dvn_prev
        w_ie = earth.omega_ie_n(lat_m)
        w_en = earth.omega_en_n(lat_m, h_m, v_m)
        zeta_n = (w_ie + w_en) * dt_s

        C_nb = quat_to_dcm(s.q_nb)
        dv_sf_n = np.einsum("...ij,...j->...i", C_nb, dv_b)
        dv_sf_n = dv_sf_n - 0.5 * cross(zeta_n, dv_sf_n)
        self.last_dv_sf_n = dv_sf_n            # specific-force increment in n, for users
        g_n = earth.gravity_n(lat_m, h_m)
        dv_n = dv_sf_n + (g_n - cross(2.0 * w_ie + w_en, v_m)) * dt_s
        v_new = s.v_n_mps + dv_n

        v_avg = s.v_n_mps + 0.5 * dv_n
        h_new = s.h_m - v_avg[..., 2] * dt_s
        h_mid = 0.5 * (s.h_m + h_new)
        r_n, _ = earth.radii_m(lat_m)
        lat_new = s.lat_rad + v_avg[..., 0] / (r_n + h_mid) * dt_s
        lat_mid = 0.5 * (s.lat_rad + lat_new)
        _, r_e = earth.radii_m(lat_mid)
        lon_new = s.lon_rad + v_avg[..., 1] / ((r_e + h_mid) * np.cos(lat_mid)) * dt_s

        q_new = quat_mul(quat_mul(rotvec_to_quat(-zeta_n), s.q_nb), rotvec_to_quat(phi_b))

        self._dlat_prev = lat_new - s.lat_rad
        self._dh_prev = h_new - s.h_m
        self._dvn_prev = dv_n
        self._dtheta_prev, self._dv_prev = dth, dv
        self.state = NavState(lat_new, lon_new, h_new, v_new, quat_normalize(q_new))
        return self.state


def body_rotation_vector(dtheta_b_rad, dtheta_prev_b_rad=None):
    """Body rotation vector (rad) over one interval from the delta-angle, with the two-sample
    (previous-cycle) coning correction ``dtheta_prev x dtheta / 12`` when the previous
    delta-angle is given."""
    if dtheta_prev_b_rad is None:
        return np.asarray(dtheta_b_rad, dtype=float)
    return dtheta_b_rad + cross(dtheta_prev_b_rad, dtheta_b_rad) / 12.0


def increments_from_rates(omega_b_radps, f_b_mps2, dt_s, omega_prev=None, f_prev=None):
    """Delta-angle (rad) and delta-velocity (m/s) over one interval from rate samples:
    trapezoidal when the previous sample is given, rectangular (sample-and-hold) otherwise."""
    omega = np.asarray(omega_b_radps, dtype=float)
    f = np.asarray(f_b_mps2, dtype=float)
    if omega_prev is None:
        return omega * dt_s, f * dt_s
    return 0.5 * (omega + omega_prev) * dt_s, 0.5 * (f + f_prev) * dt_s


class RateIntegrator:
    """Turns a stream of rate samples (MAVLink IMU messages: rad/s, m/s^2) into increments."""

    def __init__(self, trapezoidal: bool = True):
        self.trapezoidal = trapezoidal
        self._prev = None

    def reset(self) -> None:
        self._prev = None

    def push(self, omega_b_radps, f_b_mps2, dt_s):
        """Increments (dtheta_b_rad, dv_b_mps) over the interval ending at this sample."""
        prev = self._prev if self.trapezoidal else None
        out = increments_from_rates(omega_b_radps, f_b_mps2, dt_s,
                                    *(prev if prev is not None else (None, None)))
        self._prev = (np.asarray(omega_b_radps, float), np.asarray(f_b_mps2, float))
        return out
