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
explicit and second order. A leading batch dimension runs many realizations at once; the
loop over them is compiled (numba), so one realization and a batch share one code path.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from . import earth
from .attitude import cross, quat_mul4, quat_to_dcm, rotvec_quat4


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


@njit(cache=True)
def _cross_into(a0, a1, a2, b0, b1, b2):
    """Cross product a x b of two 3-vectors given by their components (one frame), as a
    3-tuple in the product of their units."""
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@njit(cache=True)
def _mechanize(lat, lon, h, v, q, dth, dv, dt, prev_dth, prev_dv, prev_dpos, prev_dvn,
               has_prev, coning, sculling, dv_sf_out):
    """One IMU interval of ``dt`` s for every realization b, in place (the module
    docstring's equations): geodetic lat, lon (rad), h (m), NED velocity v (m/s) and the
    attitude q (q_nb, body FRD -> NED, scalar first, normalized with a non-negative scalar
    part) from the body-frame increments dth (rad) and dv (m/s), (B, 3). ``prev_*`` hold
    the previous interval's increments, (lat, h) change and NED velocity change for the
    two-sample corrections and the mid-interval extrapolation (read when ``has_prev``,
    then overwritten); ``dv_sf_out`` (B, 3) receives the interval's specific-force
    velocity increment in NED (m/s, without gravity and Coriolis)."""
    w_e = earth.OMEGA_IE_RADPS
    for b in range(lat.shape[0]):
        t0, t1, t2 = dth[b, 0], dth[b, 1], dth[b, 2]
        u0, u1, u2 = dv[b, 0], dv[b, 1], dv[b, 2]
        phi0, phi1, phi2 = t0, t1, t2
        c0, c1, c2 = _cross_into(t0, t1, t2, u0, u1, u2)
        s0, s1, s2 = u0 + 0.5 * c0, u1 + 0.5 * c1, u2 + 0.5 * c2
        if has_prev:
            p0, p1, p2 = prev_dth[b, 0], prev_dth[b, 1], prev_dth[b, 2]
            if coning:
                k0, k1, k2 = _cross_into(p0, p1, p2, t0, t1, t2)
                phi0, phi1, phi2 = t0 + k0 / 12.0, t1 + k1 / 12.0, t2 + k2 / 12.0
            if sculling:
                a0, a1, a2 = _cross_into(p0, p1, p2, u0, u1, u2)
                e0, e1, e2 = _cross_into(prev_dv[b, 0], prev_dv[b, 1], prev_dv[b, 2], t0, t1, t2)
                s0, s1, s2 = s0 + (a0 + e0) / 12.0, s1 + (a1 + e1) / 12.0, s2 + (a2 + e2) / 12.0
            lat_m = lat[b] + 0.5 * prev_dpos[b, 0]
            h_m = h[b] + 0.5 * prev_dpos[b, 1]
            vm0 = v[b, 0] + 0.5 * prev_dvn[b, 0]
            vm1 = v[b, 1] + 0.5 * prev_dvn[b, 1]
            vm2 = v[b, 2] + 0.5 * prev_dvn[b, 2]
        else:
            lat_m, h_m = lat[b], h[b]
            vm0, vm1, vm2 = v[b, 0], v[b, 1], v[b, 2]
        r_n, r_e = earth.radii_scalar_m(lat_m)
        sl, cl = np.sin(lat_m), np.cos(lat_m)
        wie0, wie2 = w_e * cl, -w_e * sl
        wen0 = vm1 / (r_e + h_m)
        wen1 = -vm0 / (r_n + h_m)
        wen2 = -vm1 * sl / cl / (r_e + h_m)
        z0, z1, z2 = (wie0 + wen0) * dt, wen1 * dt, (wie2 + wen2) * dt
        # C_nb from q
        qw, qx, qy, qz = q[b, 0], q[b, 1], q[b, 2], q[b, 3]
        f0 = ((qw * qw + qx * qx - qy * qy - qz * qz) * s0 + 2 * (qx * qy - qw * qz) * s1
              + 2 * (qx * qz + qw * qy) * s2)
        f1 = (2 * (qx * qy + qw * qz) * s0 + (qw * qw - qx * qx + qy * qy - qz * qz) * s1
              + 2 * (qy * qz - qw * qx) * s2)
        f2 = (2 * (qx * qz - qw * qy) * s0 + 2 * (qy * qz + qw * qx) * s1
              + (qw * qw - qx * qx - qy * qy + qz * qz) * s2)
        r0, r1, r2 = _cross_into(z0, z1, z2, f0, f1, f2)
        f0, f1, f2 = f0 - 0.5 * r0, f1 - 0.5 * r1, f2 - 0.5 * r2
        dv_sf_out[b, 0], dv_sf_out[b, 1], dv_sf_out[b, 2] = f0, f1, f2
        g = earth.gravity_scalar_mps2(lat_m, h_m)
        co0, co1, co2 = _cross_into(2 * wie0 + wen0, wen1, 2 * wie2 + wen2, vm0, vm1, vm2)
        dvn0 = f0 - co0 * dt
        dvn1 = f1 - co1 * dt
        dvn2 = f2 + (g - co2) * dt
        va0, va1, va2 = v[b, 0] + 0.5 * dvn0, v[b, 1] + 0.5 * dvn1, v[b, 2] + 0.5 * dvn2
        h_new = h[b] - va2 * dt
        h_mid = 0.5 * (h[b] + h_new)
        lat_new = lat[b] + va0 / (r_n + h_mid) * dt
        lat_mid = 0.5 * (lat[b] + lat_new)
        _, r_e2 = earth.radii_scalar_m(lat_mid)
        lon[b] += va1 / ((r_e2 + h_mid) * np.cos(lat_mid)) * dt
        prev_dpos[b, 0] = lat_new - lat[b]
        prev_dpos[b, 1] = h_new - h[b]
        lat[b], h[b] = lat_new, h_new
        v[b, 0] += dvn0
        v[b, 1] += dvn1
        v[b, 2] += dvn2
        prev_dvn[b, 0], prev_dvn[b, 1], prev_dvn[b, 2] = dvn0, dvn1, dvn2
        # q <- q(-zeta) * q * q(phi)
        a = rotvec_quat4(-z0, -z1, -z2)
        bq = rotvec_quat4(phi0, phi1, phi2)
        m = quat_mul4(qw, qx, qy, qz, bq[0], bq[1], bq[2], bq[3])
        r = quat_mul4(a[0], a[1], a[2], a[3], m[0], m[1], m[2], m[3])
        nrm = np.sqrt(r[0] ** 2 + r[1] ** 2 + r[2] ** 2 + r[3] ** 2)
        if r[0] < 0.0:
            nrm = -nrm
        q[b, 0], q[b, 1], q[b, 2], q[b, 3] = r[0] / nrm, r[1] / nrm, r[2] / nrm, r[3] / nrm
        prev_dth[b, 0], prev_dth[b, 1], prev_dth[b, 2] = t0, t1, t2
        prev_dv[b, 0], prev_dv[b, 1], prev_dv[b, 2] = u0, u1, u2


class Strapdown:
    """Strapdown integrator holding the previous increments for the two-sample corrections
    (a compiled kernel loops over the realizations).

    ``coning=False`` / ``sculling=False`` switch the corrections off (for tests that show
    what they buy).
    """

    def __init__(self, state: NavState, coning: bool = True, sculling: bool = True):
        self.state = state.copy()
        self.coning = coning
        self.sculling = sculling
        self._shape = np.shape(self.state.lat_rad)
        self._B = B = int(np.prod(self._shape))
        self._prev_dth = np.zeros((B, 3))
        self._prev_dv = np.zeros((B, 3))
        self._prev_dpos = np.zeros((B, 2))     # last step's (lat, h) change, for mid-interval
        self._prev_dvn = np.zeros((B, 3))      # last step's NED velocity change
        self._has_prev = False
        self.last_dv_sf_n = np.zeros(self._shape + (3,))   # specific-force increment in n

    def reset_history(self) -> None:
        """Forget the previous interval (after a gap in the IMU stream or a reset)."""
        self._has_prev = False

    def step(self, dtheta_b_rad, dv_b_mps, dt_s) -> NavState:
        """Advance the state by one IMU interval of ``dt_s`` seconds with increments
        ``dtheta_b_rad`` (rad) and ``dv_b_mps`` (m/s) in the body frame."""
        s, shp, B = self.state, self._shape, self._B
        # the new state in new arrays: whoever holds the previous one keeps it unchanged
        lat, lon, h = _copy(s.lat_rad, (B,)), _copy(s.lon_rad, (B,)), _copy(s.h_m, (B,))
        v, q = _copy(s.v_n_mps, (B, 3)), _copy(s.q_nb, (B, 4))
        dth = _per_realization(dtheta_b_rad, shp, B)
        dv = _per_realization(dv_b_mps, shp, B)
        dv_sf = np.empty((B, 3))
        _mechanize(lat, lon, h, v, q, dth, dv, float(dt_s), self._prev_dth, self._prev_dv,
                   self._prev_dpos, self._prev_dvn, self._has_prev, self.coning,
                   self.sculling, dv_sf)
        self._has_prev = True
        if shp == (B,):                     # a batch (the filter's): the kernel's shapes
            self.last_dv_sf_n = dv_sf
            self.state = NavState(lat, lon, h, v, q)
        else:
            self.last_dv_sf_n = dv_sf.reshape(shp + (3,))
            self.state = NavState(lat.reshape(shp), lon.reshape(shp), h.reshape(shp),
                                  v.reshape(shp + (3,)), q.reshape(shp + (4,)))
        return self.state


def _copy(a, shape):
    """A float copy of ``a`` in ``shape``."""
    out = np.array(a, dtype=float)
    return out if out.shape == shape else out.reshape(shape)


def _per_realization(vec, shape, B):
    """A 3-vector, or one per realization of the batch ``shape``, as a contiguous (B, 3)
    float array (no copy when it is one already)."""
    a = np.asarray(vec, dtype=float)
    if a.shape != shape + (3,):
        a = np.broadcast_to(a, shape + (3,))
    a = np.ascontiguousarray(a)
    return a if a.shape == (B, 3) else a.reshape(B, 3)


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
    prev = None if omega_prev is None else np.array((omega_prev, f_prev), dtype=float)
    inc = _increments(np.array((omega_b_radps, f_b_mps2), dtype=float), prev, dt_s)
    return inc[0], inc[1]


def _increments(rates, prev, dt_s):
    """Increments over ``dt_s`` of the stacked rates (omega rad/s, f m/s^2), (2, ..., 3):
    trapezoidal with the previous rates ``prev``, rectangular without."""
    return rates * dt_s if prev is None else (rates + prev) * (0.5 * dt_s)


class RateIntegrator:
    """Turns a stream of rate samples (MAVLink IMU messages: rad/s, m/s^2) into increments."""

    def __init__(self, trapezoidal: bool = True):
        self.trapezoidal = trapezoidal
        self._prev = None             # the previous sample's (omega, f), (2, 3)

    def reset(self) -> None:
        self._prev = None

    def push(self, omega_b_radps, f_b_mps2, dt_s):
        """Increments (dtheta_b_rad, dv_b_mps) over the interval ending at this sample."""
        rates = np.array((omega_b_radps, f_b_mps2), dtype=float)
        prev, self._prev = self._prev, rates
        inc = _increments(rates, prev if self.trapezoidal else None, dt_s)
        return inc[0], inc[1]
