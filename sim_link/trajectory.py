"""Truth trajectories: a flight plan of smooth segments on the rotating WGS-84 Earth, and
the exact increments a perfect strapdown sensor block would output along it.

The plan drives three channels, each a sum of quintic smooth-step ramps (continuous up to
the second derivative): ground speed ``V``, turn rate ``r`` (heading ``psi`` is its exact
integral) and flight-path angle ``gamma``. Attitude follows: yaw = psi, pitch = gamma +
angle of attack, roll = atan(V r cos(gamma) / g0) (a coordinated turn); for a ground
vehicle pitch = gamma and roll = 0. Velocity and its
derivative are analytic; geodetic position is integrated by RK4 on a fine grid.
Specific force and body rate come from the navigation equations read backwards:

    f_b = C_bn (dv_n/dt + (2 omega_ie + omega_en) x v_n - g_n)
    omega_ib_b = omega_nb_b + C_bn (omega_ie + omega_en)

and the increments are their integrals over each IMU interval (5-point Gauss-Legendre).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kns_service.configschema import param
from kns_service.nav import earth
from kns_service.nav.earth import G0_MPS2
from kns_service.nav.attitude import (cross, euler_rates_to_body_rate, euler_to_dcm,
                                      euler_to_quat, matvec)



def _smoothstep(u):
    """Quintic smooth step S(u), S'(u), S''(u) and its integral from 0 to u, u clipped."""
    u = np.clip(u, 0.0, 1.0)
    s = u**3 * (10.0 - 15.0 * u + 6.0 * u**2)
    ds = 30.0 * u**2 * (1.0 - u) ** 2
    dds = 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u)
    integral = u**4 * (2.5 - 3.0 * u + u**2)
    return s, ds, dds, integral


class SmoothChannel:
    """A scalar profile x(t) = x0 + sum_i dx_i S((t - t0_i) / T_i)."""

    def __init__(self, x0: float):
        self.x0 = float(x0)
        self.ramps: list[tuple[float, float, float]] = []   # (t0_s, duration_s, dx)

    def add_ramp(self, t0_s: float, duration_s: float, dx: float) -> None:
        if dx != 0.0:
            self.ramps.append((float(t0_s), float(duration_s), float(dx)))

    def value_at(self, t_s: float) -> float:
        return float(self.eval(np.array([t_s]))[0][0])

    def eval(self, t_s):
        """x, x', x'' and the integral of x from 0, at the times t_s (array)."""
        t = np.asarray(t_s, dtype=float)
        x = np.full(t.shape, self.x0)
        dx = np.zeros(t.shape)
        ddx = np.zeros(t.shape)
        ix = self.x0 * t
        for t0, dur, d in self.ramps:
            s, ds, dds, integ = _smoothstep((t - t0) / dur)
            x += d * s
            dx += d * ds / dur
            ddx += d * dds / dur**2
            ix += d * (dur * integ + np.maximum(t - t0 - dur, 0.0))
        return x, dx, ddx, ix


SEGMENT_KINDS = ("hold", "cruise", "accelerate", "climb", "descend", "turn")


@dataclass(frozen=True)
class Segment:
    """One flight-plan segment; fields a kind does not use keep their defaults."""

    kind: str = param(choices=SEGMENT_KINDS)
    duration_s: float = param(0.0, min=0.0, unit="s",
                              doc="hold, cruise, accelerate; a minimum for the others")
    to_speed_mps: float = param(0.0, min=0.0, max=400.0, unit="m/s", doc="accelerate")
    dh_m: float = param(0.0, min=0.0, unit="m", doc="climb, descend: height change")
    rate_mps: float = param(5.0, min=0.1, max=100.0, unit="m/s",
                            doc="climb, descend: vertical speed on the plateau")
    transition_s: float = param(5.0, min=0.5, max=120.0, unit="s",
                                doc="climb, descend, turn: pitch-over / roll-in time")
    bank_deg: float = param(30.0, min=1.0, max=75.0, unit="deg", doc="turn")
    heading_change_deg: float = param(90.0, min=-1080.0, max=1080.0, unit="deg",
                                      doc="turn, positive to the right")


@dataclass(frozen=True)
class VelocityRamp:
    """A multirotor's NED velocity changing by ``dv_ned_mps`` over a smooth step."""

    t0_s: float = param(min=0.0, unit="s", doc="from the start of motion")
    duration_s: float = param(min=0.1, unit="s")
    dv_ned_mps: tuple[float, float, float] = param(min=-30.0, max=30.0, unit="m/s")


@dataclass(frozen=True)
class YawRateRamp:
    """A multirotor's yaw rate changing by ``d_rate_dps`` over a smooth step."""

    t0_s: float = param(min=0.0, unit="s", doc="from the start of motion")
    duration_s: float = param(min=0.1, unit="s")
    d_rate_dps: float = param(min=-180.0, max=180.0, unit="deg/s")


@dataclass(frozen=True)
class MultirotorPlan:
    """A multirotor's flight (sim_link.multirotor): velocity and yaw-rate ramps from rest,
    its rotor drag and a constant wind."""

    mu_per_s: tuple[float, float] = param((0.2, 0.2), min=0.0, max=5.0, unit="1/s",
                                          doc="drag coefficient, body x and y")
    wind_ne_mps: tuple[float, float] = param((0.0, 0.0), min=-30.0, max=30.0, unit="m/s")
    leg: tuple[VelocityRamp, ...] = param(default_factory=tuple)
    yaw: tuple[YawRateRamp, ...] = param(default_factory=tuple)


@dataclass(frozen=True)
class TrajectoryConfig:
    """Start point and flight plan of a truth trajectory: fixed-wing segments, or with
    ``multirotor`` a multirotor's plan (then only ``hold`` segments, which delay it)."""

    lat_deg: float = param(56.3, min=-89.0, max=89.0, unit="deg")
    lon_deg: float = param(44.0, min=-180.0, max=180.0, unit="deg")
    h_m: float = param(150.0, min=-400.0, max=20000.0, unit="m", doc="ellipsoidal height")
    heading_deg: float = param(0.0, min=-360.0, max=360.0, unit="deg")
    speed_mps: float = param(0.0, min=0.0, max=400.0, unit="m/s")
    aoa_deg: float = param(0.0, min=-10.0, max=20.0, unit="deg",
                           doc="angle of attack (pitch = flight-path angle + aoa); with "
                               "aoa_ref_speed_mps, its value in level flight at that speed")
    aoa_ref_speed_mps: float | None = param(
        None, min=1.0, max=400.0, unit="m/s",
        doc="lift-balance angle of attack: aoa scales with the load factor and as "
            "(V_ref^2 + c^2) / (V^2 + c^2), c = V_ref / 2; default: constant aoa")
    duration_s: float = param(600.0, min=1.0, unit="s", doc="padded with cruise")
    ground: bool = param(False, doc="a ground vehicle: the body stays level in turns (no "
                                    "bank: the turn is felt as lateral specific force), "
                                    "pitch = the path's slope, no angle of attack")
    segment: tuple[Segment, ...] = param(default_factory=tuple)
    multirotor: MultirotorPlan | None = param(None)

    def __post_init__(self):
        if self.multirotor is not None and any(g.kind != "hold" for g in self.segment):
            raise ValueError("a multirotor plan takes only 'hold' segments (its delay)")

    def build(self) -> "Trajectory":
        if self.multirotor is not None:
            from .multirotor import MultirotorTrajectory
            m, delay = self.multirotor, sum(g.duration_s for g in self.segment)
            return MultirotorTrajectory(
                lat_deg=self.lat_deg, lon_deg=self.lon_deg, h_m=self.h_m,
                heading_deg=self.heading_deg, duration_s=self.duration_s,
                mu_per_s=m.mu_per_s, wind_ne_mps=m.wind_ne_mps,
                velocity_ramps=[(r.t0_s + delay, r.duration_s, *r.dv_ned_mps) for r in m.leg],
                yaw_rate_ramps=[(r.t0_s + delay, r.duration_s, r.d_rate_dps) for r in m.yaw])
        return Trajectory(self.segment, self.lat_deg, self.lon_deg, self.h_m,
                          self.heading_deg, self.speed_mps, self.aoa_deg, self.duration_s,
                          self.aoa_ref_speed_mps, self.ground)


@dataclass(frozen=True)
class TruthState:
    """Truth at an array of times; every array has the time axis first."""

    t_s: np.ndarray
    lat_rad: np.ndarray
    lon_rad: np.ndarray
    h_m: np.ndarray
    v_n_mps: np.ndarray          # (T, 3) NED
    a_n_mps2: np.ndarray         # (T, 3) d v_n / dt as seen in the n frame
    euler_rad: np.ndarray        # (T, 3) roll, pitch, yaw
    C_nb: np.ndarray             # (T, 3, 3)
    omega_ib_b_radps: np.ndarray # (T, 3)
    f_b_mps2: np.ndarray         # (T, 3)

    @property
    def q_nb(self) -> np.ndarray:
        return euler_to_quat(self.euler_rad)


class Trajectory:
    """Truth built from a flight plan; start of motion at t = 0 (unless the plan holds)."""

    def __init__(self, segments, lat_deg: float, lon_deg: float, h_m: float,
                 heading_deg: float, speed_mps: float = 0.0, aoa_deg: float = 0.0,
                 duration_s: float | None = None, aoa_ref_speed_mps: float | None = None,
                 ground: bool = False):
        self.ground = ground
        self.lat0_rad = np.radians(lat_deg)
        self.lon0_rad = np.radians(lon_deg)
        self.h0_m = float(h_m)
        self.aoa_rad = np.radians(aoa_deg)
        self.aoa_ref_speed_mps = aoa_ref_speed_mps
        self.speed = SmoothChannel(speed_mps)
        self.turn_rate = SmoothChannel(0.0)
        self.gamma = SmoothChannel(0.0)
        self.psi0_rad = np.radians(heading_deg)
        self.segment_times: list[tuple[str, float, float]] = []
        t = 0.0
        for seg in segments:
            t0 = t
            t = self._add(seg, t)
            self.segment_times.append((seg.kind, t0, t))
        if duration_s is not None and duration_s > t:
            self.segment_times.append(("cruise", t, float(duration_s)))
            t = float(duration_s)
        self.duration_s = t
        self._integrate_position()

    def _add(self, seg: Segment, t: float) -> float:
        v = self.speed.value_at(t)
        if seg.kind in ("hold", "cruise"):
            return t + seg.duration_s
        if seg.kind == "accelerate":
            self.speed.add_ramp(t, seg.duration_s, seg.to_speed_mps - v)
            return t + seg.duration_s
        if seg.kind in ("climb", "descend"):
            if v <= 0.0 or seg.rate_mps >= v:
                raise ValueError(f"{seg.kind} needs speed above its rate (speed {v:.1f} m/s)")
            sign = 1.0 if seg.kind == "climb" else -1.0
            g_c = sign * np.arcsin(seg.rate_mps / v)
            tr = seg.transition_s
            hold = max(seg.dh_m / seg.rate_mps - tr, 0.0)
            self.gamma.add_ramp(t, tr, g_c)
            self.gamma.add_ramp(t + tr + hold, tr, -g_c)
            return max(t + 2 * tr + hold, t + seg.duration_s)
        if seg.kind == "turn":
            if v <= 0.0:
                raise ValueError("turn needs a non-zero speed")
            sign = np.sign(seg.heading_change_deg)
            r = sign * G0_MPS2 * np.tan(np.radians(seg.bank_deg)) / v
            tr = seg.transition_s
            hold = max(np.radians(abs(seg.heading_change_deg)) / abs(r) - tr, 0.0)
            self.turn_rate.add_ramp(t, tr, r)
            self.turn_rate.add_ramp(t + tr + hold, tr, -r)
            return max(t + 2 * tr + hold, t + seg.duration_s)
        raise ValueError(f"unknown segment kind {seg.kind!r}")

    # --- kinematics -------------------------------------------------------------------
    def _kinematics(self, t):
        V, dV, _, _ = self.speed.eval(t)
        r, dr, _, ipsi = self.turn_rate.eval(t)
        g, dg, _, _ = self.gamma.eval(t)
        psi = self.psi0_rad + ipsi
        cg, sg, cp, sp = np.cos(g), np.sin(g), np.cos(psi), np.sin(psi)
        v_n = np.stack([V * cg * cp, V * cg * sp, -V * sg], axis=-1)
        a_n = np.stack([dV * cg * cp - V * sg * dg * cp - V * cg * sp * r,
                        dV * cg * sp - V * sg * dg * sp + V * cg * cp * r,
                        -dV * sg - V * cg * dg], axis=-1)
        u = V * r * cg / G0_MPS2
        du = (dV * r * cg + V * dr * cg - V * r * sg * dg) / G0_MPS2
        roll, droll = np.arctan(u), du / (1.0 + u * u)
        aoa, daoa = self._aoa(V, dV, g, dg, u, du)
        if self.ground:                       # no bank, no angle of attack
            roll, droll = np.zeros_like(V), np.zeros_like(V)
            aoa, daoa = np.zeros_like(V), np.zeros_like(V)
        euler = np.stack([roll, g + aoa, psi], axis=-1)
        euler_rate = np.stack([droll, dg + daoa, r], axis=-1)
        return v_n, a_n, euler, euler_rate

    def _aoa(self, V, dV, g, dg, u, du):
        """Angle of attack (rad) and its rate (rad/s). Lift balance: the lift coefficient,
        hence aoa, goes with the load factor n = cos(gamma) / cos(roll) = cos(gamma)
        sqrt(1 + u^2) over the dynamic pressure ~ V^2 (softened by c^2 at low speed)."""
        if self.aoa_ref_speed_mps is None:
            return np.full_like(V, self.aoa_rad), np.zeros_like(V)
        c2 = 0.25 * self.aoa_ref_speed_mps**2
        num = self.aoa_ref_speed_mps**2 + c2
        root = np.sqrt(1.0 + u * u)
        n, dn = np.cos(g) * root, -np.sin(g) * dg * root + np.cos(g) * u * du / root
        s, ds = num / (V * V + c2), -2.0 * num * V * dV / (V * V + c2) ** 2
        return self.aoa_rad * n * s, self.aoa_rad * (dn * s + n * ds)

    def _integrate_position(self, step_s: float = 0.05) -> None:
        """Geodetic position on a grid by classical RK4 (velocity is analytic, so the
        stage velocities are evaluated in one vectorized call), kept with its rates for
        cubic Hermite interpolation in between."""
        n = int(np.ceil((self.duration_s + 1.0) / step_s))
        t = np.arange(n + 1) * step_s
        v_node = self._kinematics(t)[0]
        v_mid = self._kinematics(t[:-1] + 0.5 * step_s)[0]
        y = np.empty((n + 1, 3))
        dy = np.empty((n + 1, 3))
        y[0] = (self.lat0_rad, self.lon0_rad, self.h0_m)

        def f(yy, v):
            return np.array(earth.lla_rates(yy[0], yy[2], v))

        for i in range(n):
            k1 = f(y[i], v_node[i])
            k2 = f(y[i] + 0.5 * step_s * k1, v_mid[i])
            k3 = f(y[i] + 0.5 * step_s * k2, v_mid[i])
            k4 = f(y[i] + step_s * k3, v_node[i + 1])
            dy[i] = k1
            y[i + 1] = y[i] + step_s / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        dy[n] = f(y[n], v_node[n])
        self._grid_step_s = step_s
        self._y, self._dy = y, dy

    def _position(self, t):
        """(lat_rad, lon_rad, h_m) at times t by cubic Hermite interpolation of the grid."""
        h = self._grid_step_s
        i = np.clip((t / h).astype(int), 0, len(self._y) - 2)
        s = ((t - i * h) / h)[:, None]
        h00 = 2 * s**3 - 3 * s**2 + 1
        h10 = s**3 - 2 * s**2 + s
        h01 = -2 * s**3 + 3 * s**2
        h11 = s**3 - s**2
        p = h00 * self._y[i] + h10 * h * self._dy[i] + h01 * self._y[i + 1] + h11 * h * self._dy[i + 1]
        return p[:, 0], p[:, 1], p[:, 2]

    def state_at(self, t_s) -> TruthState:
        """Truth at the times ``t_s`` (s, array; clipped to [0, duration])."""
        t = np.clip(np.atleast_1d(np.asarray(t_s, dtype=float)), 0.0, self.duration_s + 1.0)
        lat, lon, h = self._position(t)
        v_n, a_n, euler, deul = self._kinematics(t)
        C_nb = euler_to_dcm(euler)
        omega_nb_b = euler_rates_to_body_rate(euler, deul)
        w_ie = earth.omega_ie_n(lat)
        w_en = earth.omega_en_n(lat, h, v_n)
        C_bn = np.swapaxes(C_nb, -1, -2)
        omega_ib_b = omega_nb_b + matvec(C_bn, w_ie + w_en)
        f_n = a_n + cross(2.0 * w_ie + w_en, v_n) - earth.gravity_n(lat, h)
        return TruthState(t, lat, lon, h, v_n, a_n, euler, C_nb, omega_ib_b, matvec(C_bn, f_n))

    def increments_over(self, t_s):
        """Exact increments over the intervals between consecutive times ``t_s`` (K+1,):
        (dtheta_b_rad (K, 3), dv_b_mps (K, 3)), 5-point Gauss-Legendre per interval."""
        t = np.asarray(t_s, dtype=float)
        x, w = np.polynomial.legendre.leggauss(5)
        dt = np.diff(t)
        k = len(dt)
        nodes = (t[:-1, None] + 0.5 * dt[:, None] * (1.0 + x)[None, :]).ravel()
        st = self.state_at(nodes)
        wq = (0.5 * dt[:, None] * w[None, :])[..., None]
        return ((st.omega_ib_b_radps.reshape(k, 5, 3) * wq).sum(axis=1),
                (st.f_b_mps2.reshape(k, 5, 3) * wq).sum(axis=1))

    def imu_increments(self, rate_hz: float, t_end_s: float | None = None, chunk: int = 20000):
        """Exact increments over [t_k-1, t_k] for t_k = k / rate_hz: returns
        (t_s (K+1,), dtheta_b_rad (K, 3), dv_b_mps (K, 3))."""
        t_end = self.duration_s if t_end_s is None else t_end_s
        n = int(round(t_end * rate_hz))
        t = np.arange(n + 1) / rate_hz
        dtheta = np.empty((n, 3))
        dv = np.empty((n, 3))
        for k0 in range(0, n, chunk):
            k1 = min(k0 + chunk, n)
            dtheta[k0:k1], dv[k0:k1] = self.increments_over(t[k0:k1 + 1])
        return t, dtheta, dv
