"""MAVLink outputs towards the autopilot (SPEC 4.2): NavSolution -> frames.

Streams (each at its configured rate on the monotonic clock, all triggered by the primary
IMU's arrivals so that every output carries the state predicted to the newest IMU sample):

- ``ODOMETRY``: ``frame_id`` LOCAL_FRD (earth-fixed, x along ``frd_heading_deg``, default
  north: then identical to NED) or LOCAL_NED; ``child_frame_id`` BODY_FRD. Position in the
  frame from the origin (configured, or the first valid position), m; quaternion of the
  body in the frame (w, x, y, z); velocity and body rates in the body frame (m/s, rad/s);
  ``pose_covariance`` over (x, y, z, roll, pitch, yaw) and ``velocity_covariance`` over
  (vx, vy, vz, rollspeed, pitchspeed, yawspeed), each the 21-element row-major upper
  triangle of the 6x6 matrix (first element NaN when the filter does not estimate the
  block); ``reset_counter`` = the core's counter + one per resumption after a quiet
  spell, mod 256; ``quality`` 0-100; ``estimator_type`` as configured. Not sent while the
  solution is invalid, built from data older than ``max_age_s``, or (``max_sigma_h_m``)
  too uncertain.
- ``GLOBAL_POSITION_INT`` (lat/lon degE7, alt mm MSL, relative_alt mm above the origin,
  velocity cm/s NED, heading cdeg), not sent while invalid.
- ``GPS_INPUT`` (optional, ArduPilot ``GPS1_TYPE=14``) with accuracies from the
  covariance and GPS week time from the wall clock; ``ESTIMATOR_STATUS`` (optional).
- ``HEARTBEAT`` (MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, our component id),
  ``STATUSTEXT`` (split into 50-byte chunks with id/chunk_seq), ``TIMESYNC``.

The message set and the frames are plain data here, so autopilot profiles (ArduPilot,
PX4) are a matter of configuration values (docs/config.md).
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .nav.attitude import quat_mul, skew
from .nav.earth import A_M, E2

MODE_NUMBER = {"align": 0, "inertial": 1, "gnss": 2, "rvs": 3}
SEVERITY = {"emergency": 0, "alert": 1, "critical": 2, "error": 3, "warning": 4,
            "notice": 5, "info": 6, "debug": 7}
STATUSTEXT_CHUNK = 50
GPS_EPOCH_UNIX_S = 315964800.0
GPS_LEAP_S = 18.0                      # GPS - UTC since 2017-01-01
_I16 = 32767


_UPPER_6X6 = np.triu_indices(6)           # row-major: (0,0), (0,1) .. (0,5), (1,1) ..


def upper_triangle(m: np.ndarray) -> list[float]:
    """The 21 row-major upper-triangle elements of a 6x6 matrix (MAVLink covariance order)."""
    return np.asarray(m, dtype=float)[_UPPER_6X6].tolist()


def from_upper_triangle(u) -> np.ndarray:
    """The symmetric 6x6 matrix of a 21-element row-major upper triangle."""
    m = np.empty((6, 6))
    k = 0
    for i in range(6):
        for j in range(i, 6):
            m[i, j] = m[j, i] = u[k]
            k += 1
    return m


def _ecef(lat_rad: float, lon_rad: float, h_m: float) -> tuple[float, float, float]:
    r_e = A_M / math.sqrt(1.0 - E2 * math.sin(lat_rad) ** 2)
    cl = math.cos(lat_rad)
    return ((r_e + h_m) * cl * math.cos(lon_rad), (r_e + h_m) * cl * math.sin(lon_rad),
            (r_e * (1.0 - E2) + h_m) * math.sin(lat_rad))


def ned_from_origin_m(lat_rad: float, lon_rad: float, h_m: float, origin) -> tuple[float, float, float]:
    """NED position (m) of a point relative to ``origin`` (lat_rad, lon_rad, h_m), exact
    through ECEF (scalar form of ``kns_service.nav.earth.ned_offset_m``)."""
    lat0, lon0, h0 = origin
    x, y, z = _ecef(lat_rad, lon_rad, h_m)
    x0, y0, z0 = _ecef(lat0, lon0, h0)
    dx, dy, dz = x - x0, y - y0, z - z0
    sl, cl, so, co = math.sin(lat0), math.cos(lat0), math.sin(lon0), math.cos(lon0)
    return (-sl * co * dx - sl * so * dy + cl * dz, -so * dx + co * dy,
            -cl * co * dx - cl * so * dy - sl * dz)


def _rz(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def quat_to_dcm(q) -> np.ndarray:
    """C_nb of a unit quaternion q_nb (w, x, y, z)."""
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def euler_from_psi_jacobian(euler_rad) -> np.ndarray:
    """d(roll, pitch, yaw) / d(psi_n): Euler-angle errors of a small rotation psi (rad) of
    the attitude about the NED axes. psi_n = M d(euler) with M's columns the NED directions
    of the roll (body x), pitch (once-yawed y) and yaw (down) axes."""
    _, pitch, yaw = euler_rad
    cy, sy, cp, tp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.tan(pitch)
    # the inverse of [[cy cp, -sy, 0], [sy cp, cy, 0], [-sin p, 0, 1]], in closed form
    return np.array([[cy / cp, sy / cp, 0.0],
                     [-sy, cy, 0.0],
                     [cy * tp, sy * tp, 1.0]])


UNKNOWN_ANGLE_VAR_RAD2 = math.pi ** 2
_EYE3 = np.eye(3)


def attitude_covariance(sol) -> np.ndarray:
    """The attitude-error covariance (psi_n, rad^2) as reported to the autopilot: an axis
    the filter holds at zero variance (the heading while it is still unknown at rest) is
    reported unknown, with variance pi^2 and no correlations."""
    p = np.array(sol.cov_att_rad2, dtype=float)
    held = ~(p.diagonal() > 0.0)
    if held.any() and np.isfinite(p).all():
        p[held, :] = 0.0
        p[:, held] = 0.0
        p[held, held] = UNKNOWN_ANGLE_VAR_RAD2
    return p


def pose_covariance(sol, R_fn: np.ndarray, p_psi: np.ndarray | None = None) -> np.ndarray:
    """6x6 covariance of (x, y, z in the output frame (m), roll, pitch, yaw (rad)); NaN
    everywhere when the filter does not estimate position or attitude. ``p_psi``: the
    :func:`attitude_covariance` of ``sol`` when already at hand."""
    p_pos = np.asarray(sol.cov_pos_ned_m2)
    if p_psi is None:
        p_psi = attitude_covariance(sol)
    out = np.zeros((6, 6))
    if not (np.isfinite(p_pos).all() and np.isfinite(p_psi).all()):
        out[:] = np.nan
        return out
    out[:3, :3] = R_fn @ p_pos @ R_fn.T
    J = euler_from_psi_jacobian(sol.euler_rad)
    out[3:, 3:] = J @ p_psi @ J.T
    return out


def velocity_covariance(sol, C_bn: np.ndarray, v_b, rate_sigma_radps: float,
                        p_psi: np.ndarray | None = None) -> np.ndarray:
    """6x6 covariance of (body-frame velocity (m/s), body rates (rad/s)): the NED velocity
    covariance rotated to the body, plus the attitude uncertainty's share
    ``[v_b x] C_bn P_psi C_nb [v_b x]^T``; rates with ``rate_sigma_radps``. ``p_psi``: the
    :func:`attitude_covariance` of ``sol`` when already at hand."""
    p_v = np.asarray(sol.cov_vel_ned_m2ps2)
    if p_psi is None:
        p_psi = attitude_covariance(sol)
    out = np.zeros((6, 6))
    if not np.isfinite(p_v).all():
        out[:] = np.nan
        return out
    pv_b = C_bn @ p_v @ C_bn.T
    if np.isfinite(p_psi).all():
        S = skew(v_b) @ C_bn
        pv_b = pv_b + S @ p_psi @ S.T
    out[:3, :3] = pv_b
    np.multiply(_EYE3, rate_sigma_radps ** 2, out=out[3:, 3:])
    return out


def sigma_h_v(sol) -> tuple[float, float]:
    """Horizontal (per axis, rms of N and E) and vertical 1-sigma of position, m (NaN if unknown)."""
    p = np.asarray(sol.cov_pos_ned_m2)
    return (math.sqrt(max(0.5 * (p[0, 0] + p[1, 1]), 0.0)) if np.isfinite(p[:2, :2]).all()
            else math.nan,
            math.sqrt(max(p[2, 2], 0.0)) if np.isfinite(p[2, 2]) else math.nan)


def gps_week_time(unix_s: float) -> tuple[int, int]:
    """(GPS week, ms of week) of a Unix time (UTC), with the current leap seconds."""
    gps_s = unix_s - GPS_EPOCH_UNIX_S + GPS_LEAP_S
    week = int(gps_s // 604800.0)
    return week, int(round((gps_s - week * 604800.0) * 1e3)) % 604800000


def deg_e7(angle_rad: float) -> int:
    """An angle (rad) in MAVLink's integer unit of 1e-7 degree."""
    return int(round(math.degrees(angle_rad) * 1e7))


def _clamp_i16(x: float) -> int:
    return max(-_I16, min(_I16, int(round(x))))


@dataclass
class _Stream:
    period_s: float
    next_s: float = -math.inf

    def due(self, t_mono_s: float) -> bool:
        """Whether a message is due at ``t_mono_s``; phase-locked to the rate, with a quarter
        period of tolerance for arrival jitter and a restart after a gap."""
        if self.period_s <= 0.0 or t_mono_s < self.next_s - 0.25 * self.period_s:
            return False
        self.next_s = (self.next_s + self.period_s if t_mono_s < self.next_s + self.period_s
                       else t_mono_s + self.period_s)
        return True


@dataclass
class OutputCounters:
    """Messages built per stream, and ODOMETRY withheld while the solution was invalid."""

    sent: dict = field(default_factory=dict)
    suppressed_invalid: int = 0
    quiet_episodes: int = 0

    def count(self, name: str) -> None:
        self.sent[name] = self.sent.get(name, 0) + 1


class MavlinkOutput:
    """Builds the output frames from solutions; owns the rates, the origin, the quiet
    logic and the MAVLink sequence numbers. No I/O: frames are returned as bytes."""

    def __init__(self, cfg, *, wall_clock: Callable[[], float] = time.time) -> None:
        self.cfg = cfg
        self.mav = mavlink.MAVLink(None, srcSystem=cfg.system_id, srcComponent=cfg.component_id)
        self._wall_clock = wall_clock
        self.origin: tuple[float, float, float] | None = cfg.origin_rad
        frame = cfg.odometry_frame
        self.frame_id = mavlink.MAV_FRAME_LOCAL_FRD if frame == "LOCAL_FRD" else mavlink.MAV_FRAME_LOCAL_NED
        self.child_frame_id = mavlink.MAV_FRAME_BODY_FRD
        heading = math.radians(cfg.frd_heading_deg) if frame == "LOCAL_FRD" else 0.0
        self._R_fn = _rz(-heading)                # NED -> output frame
        self._q_fn = (math.cos(-heading / 2), 0.0, 0.0, math.sin(-heading / 2))
        self.estimator_type = getattr(mavlink, f"MAV_ESTIMATOR_TYPE_{cfg.estimator_type}")
        self._streams = {"ODOMETRY": _Stream(_period(cfg.odometry_rate_hz)),
                         "GLOBAL_POSITION_INT": _Stream(_period(cfg.global_position_rate_hz)),
                         "GPS_INPUT": _Stream(_period(cfg.gps_input_rate_hz)),
                         "ESTIMATOR_STATUS": _Stream(_period(cfg.estimator_status_rate_hz))}
        # no stream is due before this (monotonic s): the earliest of _Stream.due's limits
        self._none_due_before_s = -math.inf
        self._builders = {"ODOMETRY": self.odometry, "GLOBAL_POSITION_INT": self.global_position_int,
                          "GPS_INPUT": self.gps_input, "ESTIMATOR_STATUS": self.estimator_status}
        self.counters = OutputCounters()
        self._quiet = False
        self.reset_bumps = 0
        self._statustext_id = 0
        self.ever_valid = False
        #: the position streams wait while True and no origin is known (the autopilot was
        #: asked for its own)
        self.origin_hold = False

    # --- framing -------------------------------------------------------------------------
    def pack(self, msg) -> bytes:
        """Frame bytes of ``msg`` (advances the sequence number)."""
        data = msg.pack(self.mav, force_mavlink1=self.cfg.mavlink1)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.counters.count(msg.get_type())
        return data

    # --- solution streams ---------------------------------------------------------------
    @property
    def stream_names(self) -> list[str]:
        """Names of every solution stream, whatever its configured rate."""
        return list(self._builders)

    def due(self, t_mono_s: float) -> list[str]:
        """Names of the solution streams due at ``t_mono_s`` (advances their schedule)."""
        if t_mono_s < self._none_due_before_s:        # most primary IMU samples
            return []
        names = [name for name, s in self._streams.items() if s.due(t_mono_s)]
        self._none_due_before_s = min((s.next_s - 0.25 * s.period_s
                                       for s in self._streams.values() if s.period_s > 0.0),
                                      default=math.inf)
        return names

    def frames(self, sol, names: list[str], time_usec: int) -> list[bytes]:
        """Frames of the streams ``names`` for solution ``sol`` stamped ``time_usec``.
        Position streams stay quiet while ``sol`` is invalid or its horizontal 1-sigma
        exceeds ``max_sigma_h_m``."""
        if not self.usable(sol) or (self.origin is None and self.origin_hold):
            if "ODOMETRY" in names:
                self.counters.suppressed_invalid += 1
                if not self._quiet and self.ever_valid:
                    self._quiet = True
                    self.counters.quiet_episodes += 1
            return []
        if self._quiet:
            self._quiet = False
            self.reset_bumps += 1            # resuming after a quiet spell: a discontinuity
        self.ever_valid = True
        if self.origin is None:
            self.origin = (sol.lat_rad, sol.lon_rad, sol.h_m)
        return [self.pack(self._builders[n](sol, time_usec)) for n in names]

    def adopt_origin(self, origin_lla: tuple[float, float, float]) -> bool:
        """Make ``origin_lla`` (lat_rad, lon_rad, h_m ellipsoidal: the autopilot's) the
        ODOMETRY frame's origin, unless one is configured; a change after outputs went out
        is a discontinuity (reset_counter). Whether it was taken."""
        if self.cfg.origin_rad is not None:
            return False
        if self.origin is not None and self.ever_valid and self.origin != origin_lla:
            self.reset_bumps += 1
        self.origin = origin_lla
        return True

    def usable(self, sol) -> bool:
        """Whether ``sol`` may be sent: valid, built from data at most ``max_age_s`` old,
        and (with a limit) its horizontal 1-sigma within ``max_sigma_h_m`` (m)."""
        limit = self.cfg.max_sigma_h_m
        return (sol.valid and sol.age_s <= self.cfg.max_age_s
                and not (limit > 0.0 and not sigma_h_v(sol)[0] <= limit))

    def reset_counter(self, sol) -> int:
        """ODOMETRY reset_counter for ``sol``: the core's resets plus our resumptions."""
        return (int(sol.reset_counter) + self.reset_bumps) & 0xFF

    def local_position(self, sol) -> np.ndarray:
        """Position (m) in the ODOMETRY frame relative to the origin."""
        return self._R_fn @ np.array(ned_from_origin_m(sol.lat_rad, sol.lon_rad, sol.h_m, self.origin))

    def odometry(self, sol, time_usec: int):
        """ODOMETRY message of ``sol`` (see the module docstring)."""
        cfg = self.cfg
        C_nb = quat_to_dcm(sol.q_nb)
        C_bn = C_nb.T
        v_b = C_bn @ np.asarray(sol.v_n_mps)
        pos = self.local_position(sol)
        q = quat_mul(self._q_fn, sol.q_nb)
        p_psi = attitude_covariance(sol)
        pose = pose_covariance(sol, self._R_fn, p_psi)
        vel = velocity_covariance(sol, C_bn, v_b, cfg.angular_rate_sigma_radps, p_psi)
        w = sol.omega_b_radps
        return self.mav.odometry_encode(
            time_usec, self.frame_id, self.child_frame_id, float(pos[0]), float(pos[1]),
            float(pos[2]), q.tolist(), float(v_b[0]), float(v_b[1]), float(v_b[2]),
            float(w[0]), float(w[1]), float(w[2]), upper_triangle(pose), upper_triangle(vel),
            self.reset_counter(sol), self.estimator_type, int(max(0, min(100, sol.quality))))

    def global_position_int(self, sol, time_usec: int):
        """GLOBAL_POSITION_INT of ``sol``."""
        h_msl = sol.h_m - self.cfg.geoid_undulation_m
        vn, ve, vd = sol.v_n_mps
        hdg = math.degrees(sol.euler_rad[2]) % 360.0
        return self.mav.global_position_int_encode(
            (time_usec // 1000) & 0xFFFFFFFF, deg_e7(sol.lat_rad), deg_e7(sol.lon_rad),
            int(round(h_msl * 1e3)),
            int(round((sol.h_m - self.origin[2]) * 1e3)), _clamp_i16(vn * 100.0),
            _clamp_i16(ve * 100.0), _clamp_i16(vd * 100.0), int(round(hdg * 100.0)) % 36000)

    def gps_input(self, sol, time_usec: int):
        """GPS_INPUT of ``sol`` (KNS as a GNSS receiver for ArduPilot GPS1_TYPE=14).
        HDOP/VDOP are the position sigmas in metres (a unit-UERE reading)."""
        sig_h, sig_v = sigma_h_v(sol)
        p_v = np.asarray(sol.cov_vel_ned_m2ps2)
        sig_vel = math.sqrt(max(float(np.nanmean(np.diag(p_v))), 0.0)) if np.isfinite(
            np.diag(p_v)).any() else 0.0
        ignore = 0
        if not math.isfinite(sig_h):
            ignore |= mavlink.GPS_INPUT_IGNORE_FLAG_HORIZONTAL_ACCURACY
            sig_h = 0.0
        if not math.isfinite(sig_v):
            ignore |= mavlink.GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY
            sig_v = 0.0
        week, week_ms = gps_week_time(self._wall_clock())
        vn, ve, vd = sol.v_n_mps
        return self.mav.gps_input_encode(
            time_usec, self.cfg.gps_input_id, ignore, week_ms, week, mavlink.GPS_FIX_TYPE_3D_FIX,
            deg_e7(sol.lat_rad), deg_e7(sol.lon_rad),
            sol.h_m - self.cfg.geoid_undulation_m, max(sig_h, 0.5), max(sig_v, 0.5), vn, ve, vd,
            sig_vel, sig_h, sig_v, self.cfg.gps_input_satellites)

    def estimator_status(self, sol, time_usec: int):
        """ESTIMATOR_STATUS of ``sol``: flags from the mode, accuracies from the covariance
        (m), the core's latest innovation test ratios (vel, pos_horiz, pos_vert, hagl; 0
        when that update has not run lately); mag_ratio and tas_ratio 0 (not measured)."""
        m = mavlink
        flags = (m.ESTIMATOR_ATTITUDE | m.ESTIMATOR_VELOCITY_HORIZ | m.ESTIMATOR_VELOCITY_VERT
                 | m.ESTIMATOR_POS_HORIZ_REL | m.ESTIMATOR_PRED_POS_HORIZ_REL)
        if sol.mode == "gnss":
            flags |= m.ESTIMATOR_POS_HORIZ_ABS | m.ESTIMATOR_POS_VERT_ABS | m.ESTIMATOR_PRED_POS_HORIZ_ABS
        elif sol.mode == "rvs":
            flags |= m.ESTIMATOR_POS_VERT_AGL
        sig_h, sig_v = sigma_h_v(sol)
        vel, pos_h, pos_v, hagl = (r if math.isfinite(r) else 0.0 for r in sol.test_ratios)
        return self.mav.estimator_status_encode(
            time_usec, flags, vel, pos_h, pos_v, 0.0, hagl, 0.0,
            sig_h if math.isfinite(sig_h) else 0.0, sig_v if math.isfinite(sig_v) else 0.0)

    # --- link-level messages -------------------------------------------------------------
    def heartbeat(self, mode: str | None, valid: bool) -> bytes:
        """HEARTBEAT: our type and component; custom_mode = the mode number (align 0,
        inertial 1, gnss 2, rvs 3); system_status BOOT before alignment, CALIBRATING while
        aligning, ACTIVE while valid, CRITICAL when invalid after having been valid."""
        m = mavlink
        if mode is None:
            status = m.MAV_STATE_BOOT
        elif valid:
            status = m.MAV_STATE_ACTIVE
        elif mode == "align" and not self.ever_valid:
            status = m.MAV_STATE_CALIBRATING
        else:
            status = m.MAV_STATE_CRITICAL
        msg = self.mav.heartbeat_encode(m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID,
                                        0, MODE_NUMBER.get(mode, 0), status)
        return self.pack(msg)

    def statustext(self, text: str, severity: str = "info") -> list[bytes]:
        """STATUSTEXT frames of ``text``: one when it fits 50 bytes, else 50-byte chunks
        sharing one id (MAVLink 2 extension fields id / chunk_seq)."""
        raw = text.encode("utf-8", "replace")
        sev = SEVERITY[severity]
        if len(raw) <= STATUSTEXT_CHUNK:
            return [self.pack(self.mav.statustext_encode(sev, raw))]
        self._statustext_id = self._statustext_id % 65535 + 1
        chunks = [raw[i:i + STATUSTEXT_CHUNK] for i in range(0, len(raw), STATUSTEXT_CHUNK)]
        return [self.pack(self.mav.statustext_encode(sev, c, self._statustext_id, k))
                for k, c in enumerate(chunks)]

    def timesync(self, tc1_ns: int, ts1_ns: int) -> bytes:
        """TIMESYNC frame (a request when ``tc1_ns`` is 0, else an answer)."""
        return self.pack(self.mav.timesync_encode(int(tc1_ns), int(ts1_ns)))


def _period(rate_hz: float) -> float:
    return 1.0 / rate_hz if rate_hz > 0 else 0.0

