"""Live scoring of the daemon's outputs against truth, from the flight controller's seat.

The emulator (``sim_link.emulator``) hands every MAVLink message the daemon sends to a
:class:`Scorer` together with the flight controller's clock at its arrival. The scorer

- maps each output's own timestamp onto simulated time (see *Time bases* below),
- compares it with the truth trajectory at that time, in batches (``flush``) so that the
  truth is evaluated vectorized,
- keeps running statistics (RMS, max, final; per mode and overall) that stay exact however
  long the flight, plus a capped time series for the plot,
- checks the output fields an autopilot relies on (ODOMETRY frames, covariances symmetric
  positive definite, ``reset_counter``, ``quality``, ``estimator_type``),
- builds the mode timeline from STATUSTEXT.

Units and frames: positions in metres, errors NED (estimate minus truth) unless the name
says ``paper`` (the paper's axes x = N, y = Up, z = E); velocities m/s; angles radians
inside, degrees in the report (``_deg``). Times ``t_s`` are simulated seconds from the start
of play (the truth trajectory's time); ``t_motion_s`` is from the start of motion.

Time bases. A message's timestamp (``time_usec``, ``time_boot_ms``) is interpreted, in
this order, as (1) the flight controller's clock, or another device clock the emulator
plays (the KNS IMU's, in serial-frames mode), if that puts its age (arrival minus valid
time) inside the plausible window; (2) the daemon's clock mapped onto the flight
controller's by a straight line fitted to the TIMESYNC exchanges (what PX4 does with a
companion's timestamps); (3) otherwise its arrival time (age 0). The count of each is in
the report (``time_base``), and the age statistics with it, in device and in wall
seconds.

ODOMETRY position is scored in the local NED frame of the daemon's origin: the origin it
sent with SET_GPS_GLOBAL_ORIGIN if it did, else the origin implied by the first
ODOMETRY / GLOBAL_POSITION_INT pair close in time (exact tangent plane through ECEF, as
``kns_service.nav.earth.ned_offset_m``). The largest disagreement of the two messages at
matched times is reported (``odometry_vs_global_m``).
"""
from __future__ import annotations

import json
import math
import re
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from kns_service.mavlink_out import from_upper_triangle
from kns_service.modes import MODES
from kns_service.nav import earth
from kns_service.nav.attitude import attitude_error_psi, quat_to_dcm, wrap_pi

SOURCES = ("global_position_int", "odometry", "gps_input")
METRICS = ("pos_h_m", "pos_v_m", "vel_mps", "vel_h_mps", "att_deg", "yaw_deg", "rate_dps")
AXES_PAPER = "x=north, y=up, z=east"
_U16_UNKNOWN = 0xFFFF
_SUPPORTED_POSE_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_FRD)
_SUPPORTED_TWIST_FRAMES = (mavlink.MAV_FRAME_BODY_FRD, mavlink.MAV_FRAME_LOCAL_NED,
                           mavlink.MAV_FRAME_LOCAL_FRD)
_MODE_ARROW = re.compile(r"->\s*([a-z_]+)")
_MODE_WORD = re.compile(r"\bmode\W+([a-z_]+)")


def ned_to_paper(v_ned) -> np.ndarray:
    """(..., 3) NED -> the paper's axes x = N, y = Up, z = E."""
    v = np.asarray(v_ned, dtype=float)
    return np.stack([v[..., 0], -v[..., 2], v[..., 1]], axis=-1)


def mode_from_text(text: str) -> str | None:
    """The mode a STATUSTEXT announces (``KNS gnss->rvs: ...``, ``mode: gnss``), or None
    when it announces none (a fault text naming GNSS is not a mode change)."""
    low = text.lower()
    for pattern in (_MODE_ARROW, _MODE_WORD):
        for word in pattern.findall(low):
            if word in MODES:
                return word
    return None


def positive_definite(m: np.ndarray) -> bool:
    """Whether the finite symmetric matrix ``m`` is positive definite (Cholesky succeeds)."""
    if not np.isfinite(m).all():
        return False
    try:
        np.linalg.cholesky(m)
    except np.linalg.LinAlgError:
        return False
    return True


class ClockMap:
    """The daemon's clock onto the flight controller's (both s): slope by least squares
    over the latest TIMESYNC pairs, offset by their lower envelope (a reading is the
    flight controller's clock when the daemon's message arrived, so it is late by the
    one-way delay, never early). With fewer than ``min_pairs`` pairs, or when they span
    less than ``min_span_s`` of the daemon's clock, the slope is the prior (the speedup:
    a real-time daemon clock against a device clock running K times faster)."""

    def __init__(self, slope_prior: float, *, window: int = 128, min_pairs: int = 4,
                 min_span_s: float = 0.5):
        self.slope_prior = float(slope_prior)
        self.min_pairs = min_pairs
        self.min_span_s = min_span_s
        self._pairs: deque[tuple[float, float]] = deque(maxlen=window)
        self._fit: tuple[float, float, float] | None = None    # (peer0, fc0, slope)

    def add(self, peer_s: float, fc_s: float) -> None:
        """One reading: the daemon's clock ``peer_s`` and the flight controller's when it
        arrived, ``fc_s`` (s)."""
        self._pairs.append((float(peer_s), float(fc_s)))
        p = np.array(self._pairs)
        peer0 = p[-1, 0]
        dp = p[:, 0] - peer0
        slope = self.slope_prior
        if len(p) >= self.min_pairs and np.ptp(p[:, 0]) >= self.min_span_s:
            dp_c, df_c = dp - dp.mean(), p[:, 1] - p[:, 1].mean()
            slope = float(np.dot(dp_c, df_c) / np.dot(dp_c, dp_c))
        fc0 = float(np.min(p[:, 1] - slope * dp))
        self._fit = (float(peer0), fc0, slope)

    @property
    def slope(self) -> float | None:
        """Flight-controller seconds per daemon second, None before the first pair."""
        return None if self._fit is None else self._fit[2]

    @property
    def pairs(self) -> int:
        return len(self._pairs)

    def to_fc(self, peer_s):
        """Flight-controller time (s) of the daemon's time ``peer_s`` (s), None without pairs."""
        if self._fit is None:
            return None
        peer0, fc0, slope = self._fit
        return fc0 + slope * (np.asarray(peer_s, dtype=float) - peer0)


class _Stat:
    """Running n, sum of squares, largest magnitude and last value of a scalar metric."""

    __slots__ = ("n", "sumsq", "max", "final")

    def __init__(self):
        self.n, self.sumsq, self.max, self.final = 0, 0.0, 0.0, math.nan

    def add(self, values: np.ndarray) -> None:
        v = np.asarray(values, dtype=float)
        v = v[np.isfinite(v)]
        if v.size:
            self.n += v.size
            self.sumsq += float(np.dot(v, v))
            self.max = max(self.max, float(np.max(np.abs(v))))
            self.final = float(v[-1])

    def as_dict(self) -> dict:
        if not self.n:
            return {"n": 0, "rms": None, "max": None, "final": None}
        return {"n": self.n, "rms": math.sqrt(self.sumsq / self.n), "max": self.max,
                "final": self.final}


class _SignedMax:
    """Per axis, the signed value at the instant of largest magnitude (the paper's
    'maximum error' of a run), of (N, 3) arrays."""

    def __init__(self):
        self.value = np.zeros(3)
        self.seen = False

    def add(self, v: np.ndarray) -> None:
        v = np.asarray(v, dtype=float).reshape(-1, 3)
        v = v[np.isfinite(v).all(axis=1)]
        if len(v):
            i = np.argmax(np.abs(v), axis=0)
            cand = v[i, np.arange(3)]
            better = np.abs(cand) > np.abs(self.value)
            self.value = np.where(better, cand, self.value)
            self.seen = True

    def as_dict(self):
        return dict(zip("xyz", map(float, self.value))) if self.seen else None


@dataclass
class _Group:
    """Statistics of one output source within one mode (or over all modes)."""

    stats: dict = field(default_factory=lambda: {m: _Stat() for m in METRICS})
    pos_max_paper_m: _SignedMax = field(default_factory=_SignedMax)
    vel_max_paper_mps: _SignedMax = field(default_factory=_SignedMax)
    nees_pos: _Stat = field(default_factory=_Stat)
    nees_vel: _Stat = field(default_factory=_Stat)
    duration_s: float = 0.0
    t_first_s: float = math.nan
    t_last_s: float = math.nan

    def as_dict(self) -> dict:
        out = {k: s.as_dict() for k, s in self.stats.items()}
        out["pos_max_paper_m"] = self.pos_max_paper_m.as_dict()
        out["vel_max_paper_mps"] = self.vel_max_paper_mps.as_dict()
        for name, s in (("nees_pos", self.nees_pos), ("nees_vel", self.nees_vel)):
            out[name + "_mean"] = s.sumsq / s.n if s.n else None   # sumsq of sqrt(NEES)
        out["t_first_s"], out["t_last_s"] = _finite_or_none(self.t_first_s), _finite_or_none(self.t_last_s)
        return out


def _finite_or_none(x):
    return float(x) if x is not None and np.isfinite(x) else None


@dataclass
class _Pending:
    msg: object
    fc_rx_s: float
    mode: str


class Scorer:
    """Scores the daemon's ODOMETRY, GLOBAL_POSITION_INT and GPS_INPUT against ``traj``.

    ``speedup``: device seconds per monotonic second (sets the plausible age window and the
    clock-map prior). ``motion_start_s``: simulated time of the start of motion (the ground
    hold before it). ``series_cap``: rows kept per source for the plot (older rows are
    thinned by two when it fills; the statistics are unaffected).
    """

    def __init__(self, traj, *, speedup: float = 1.0, motion_start_s: float = 0.0,
                 series_cap: int = 200_000, age_window_s: tuple[float, float] | None = None,
                 device_clocks_s: dict[str, float] | None = None):
        self.traj = traj
        self.speedup = float(speedup)
        self.motion_start_s = float(motion_start_s)
        k = self.speedup
        # plausible age of an output, device s: a little early (rounding) to 10 s + 3 s wall late
        self.age_window_s = age_window_s or (-0.05 - 0.01 * k, 10.0 + 3.0 * k)
        #: other device clocks an output may be stamped on: name -> (clock - FC clock), s
        self.device_clocks_s = dict(device_clocks_s or {})
        self.clock_map = ClockMap(slope_prior=k)
        self.fc_flight0_s: float | None = None
        self.origin_lla: tuple[float, float, float] | None = None   # rad, rad, m
        self.origin_source: str | None = None
        self.mode = "unknown"
        self.modes: list[dict] = []
        self.statustext: deque[dict] = deque(maxlen=500)
        self._pending: list[_Pending] = []
        self._groups: dict[tuple[str, str], _Group] = {}
        self._series: dict[str, list[np.ndarray]] = {s: [] for s in SOURCES}
        self._series_rows = {s: 0 for s in SOURCES}
        self._series_cap = series_cap
        self.counts: dict[str, int] = {}
        self.time_base = {s: {"fc": 0, **{f"{n}_clock": 0 for n in self.device_clocks_s}, "timesync": 0, "rx": 0}
                          for s in SOURCES}
        self.age = {s: _Stat() for s in SOURCES}
        self._age_sum = {s: 0.0 for s in SOURCES}
        self.checks = {
            "odometry": {"frame_id": {}, "child_frame_id": {}, "estimator_type": {},
                         "unsupported_frame": 0, "pose_cov_unknown": 0, "pose_cov_not_pd": 0,
                         "vel_cov_unknown": 0, "vel_cov_not_pd": 0, "quat_not_unit": 0,
                         "reset_counter_changes": [], "quality_min": None, "quality_max": None,
                         "odometry_vs_global_m": None},
            "global_position_int": {"hdg_unknown": 0},
        }
        self._last_reset: int | None = None
        self._gpi_ring: deque[tuple] = deque(maxlen=512)   # (t_s, lat, lon, h, vn, ve, vd)
        self._stext_parts: dict[int, list[str]] = {}
        self.live: dict = {}
        self.peer: dict | None = None

    # --- input ------------------------------------------------------------------------
    def flight_started(self, fc_flight0_s: float) -> None:
        """The flight controller's clock (s) at simulated time 0."""
        self.fc_flight0_s = float(fc_flight0_s)

    def sim_time(self, fc_s):
        """Simulated time (s) of a flight-controller time (s); None before the flight."""
        if self.fc_flight0_s is None:
            return None
        return fc_s - self.fc_flight0_s

    def timesync_pair(self, peer_s: float, fc_s: float) -> None:
        """One simultaneous reading of the daemon's and the flight controller's clocks, s."""
        self.clock_map.add(peer_s, fc_s)

    def feed(self, msg, fc_rx_s: float) -> None:
        """One decoded message from the daemon, arrived at flight-controller time ``fc_rx_s``."""
        name = msg.get_type()
        self.counts[name] = self.counts.get(name, 0) + 1
        if name in ("ODOMETRY", "GLOBAL_POSITION_INT", "GPS_INPUT"):
            self._pending.append(_Pending(msg, fc_rx_s, self.mode))
        elif name == "STATUSTEXT":
            self._statustext(msg, fc_rx_s)
        elif name == "SET_GPS_GLOBAL_ORIGIN":
            self.origin_lla = (math.radians(msg.latitude * 1e-7), math.radians(msg.longitude * 1e-7),
                               msg.altitude * 1e-3)
            self.origin_source = "SET_GPS_GLOBAL_ORIGIN"
        elif name == "HEARTBEAT":
            self.peer = {"sysid": msg.get_srcSystem(), "compid": msg.get_srcComponent(),
                         "type": msg.type, "autopilot": msg.autopilot,
                         "custom_mode": msg.custom_mode, "system_status": msg.system_status}

    def _statustext(self, msg, fc_rx_s: float) -> None:
        text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
        text = text.rstrip("\x00")
        sid = getattr(msg, "id", 0) or 0
        if sid:                              # MAVLink 2 chunked text: join the chunks
            parts = self._stext_parts.setdefault(sid, [])
            parts.append(text)
            if len(text) >= 50:
                return
            text = "".join(self._stext_parts.pop(sid))
        t_s = self.sim_time(fc_rx_s)
        entry = {"t_s": t_s, "severity": int(msg.severity), "text": text}
        self.statustext.append(entry)
        mode = mode_from_text(text)
        if mode is not None and mode != self.mode:
            self.modes.append({"t_s": t_s, "t_motion_s": None if t_s is None else t_s - self.motion_start_s,
                               "mode": mode, "text": text})
            self.mode = mode

    # --- scoring ----------------------------------------------------------------------
    def _valid_times(self, source: str, stamp_s: np.ndarray, fc_rx_s: np.ndarray) -> np.ndarray:
        """Flight-controller time of validity (s) of each output, by the first time base
        that gives a plausible age; counts the bases used and the ages."""
        lo, hi = self.age_window_s
        out = fc_rx_s.copy()
        done = stamp_s <= 0
        tb = self.time_base[source]
        candidates = [("fc", stamp_s)] + [(f"{n}_clock", stamp_s - off) for n, off in self.device_clocks_s.items()]
        mapped = self.clock_map.to_fc(stamp_s)
        if mapped is not None:
            candidates.append(("timesync", mapped))
        for name, t_fc in candidates:
            age = fc_rx_s - t_fc
            ok = ~done & (age >= lo) & (age <= hi)
            out[ok] = t_fc[ok]
            tb[name] += int(ok.sum())
            done |= ok
        tb["rx"] += int((~done).sum())
        self.age[source].add(fc_rx_s - out)
        self._age_sum[source] += float(np.sum(fc_rx_s - out))
        return out

    def flush(self) -> None:
        """Score everything received since the last flush (one vectorized truth query)."""
        if self.fc_flight0_s is None or not self._pending:
            return
        pending, self._pending = self._pending, []
        by_type: dict[str, list[_Pending]] = {}
        for p in pending:
            by_type.setdefault(p.msg.get_type(), []).append(p)
        # GLOBAL_POSITION_INT first: ODOMETRY may need it for the origin.
        for name, fn in (("GLOBAL_POSITION_INT", self._score_gpi), ("GPS_INPUT", self._score_gps_input),
                         ("ODOMETRY", self._score_odometry)):
            if name in by_type:
                fn(by_type[name])

    def _truth(self, t_s: np.ndarray):
        return self.traj.state_at(t_s)

    def _prepare(self, source: str, items: list[_Pending], stamp_s: np.ndarray):
        fc_rx = np.array([p.fc_rx_s for p in items])
        t_valid = self._valid_times(source, stamp_s, fc_rx) - self.fc_flight0_s
        keep = t_valid >= 0.0
        return t_valid, keep, np.array([p.mode for p in items], dtype=object)

    def _score_gpi(self, items: list[_Pending]) -> None:
        m = [p.msg for p in items]
        t, keep, modes = self._prepare("global_position_int", items,
                                       np.array([x.time_boot_ms * 1e-3 for x in m]))
        if not keep.any():
            return
        m = [x for x, k in zip(m, keep) if k]
        t, modes = t[keep], modes[keep]
        lat, lon = _lat_lon_rad(m)
        h = np.array([x.alt * 1e-3 for x in m])
        v = np.array([[x.vx, x.vy, x.vz] for x in m], dtype=float) * 1e-2
        hdg = np.array([x.hdg for x in m], dtype=float)
        st = self._truth(t)
        e_pos = earth.position_error_ned_m(lat, lon, h, st.lat_rad, st.lon_rad, st.h_m)
        e_vel = v - st.v_n_mps
        yaw_known = hdg != _U16_UNKNOWN
        self.checks["global_position_int"]["hdg_unknown"] += int((~yaw_known).sum())
        e_yaw = np.where(yaw_known, wrap_pi(np.radians(hdg * 1e-2) - st.euler_rad[:, 2]), np.nan)
        for row in zip(t, lat, lon, h, v[:, 0], v[:, 1], v[:, 2]):
            self._gpi_ring.append(row)
        self._accumulate("global_position_int", t, modes, e_pos, e_vel, None, e_yaw, None)

    def _score_gps_input(self, items: list[_Pending]) -> None:
        m = [p.msg for p in items]
        t, keep, modes = self._prepare("gps_input", items, np.array([x.time_usec * 1e-6 for x in m]))
        fix = np.array([x.fix_type >= mavlink.GPS_FIX_TYPE_3D_FIX for x in m])
        keep &= fix
        if not keep.any():
            return
        m = [x for x, k in zip(m, keep) if k]
        t, modes = t[keep], modes[keep]
        lat, lon = _lat_lon_rad(m)
        h = np.array([x.alt for x in m], dtype=float)
        v = np.array([[x.vn, x.ve, x.vd] for x in m], dtype=float)
        st = self._truth(t)
        e_pos = earth.position_error_ned_m(lat, lon, h, st.lat_rad, st.lon_rad, st.h_m)
        self._accumulate("gps_input", t, modes, e_pos, v - st.v_n_mps, None, None, None)

    def _infer_origin(self, t_s: float, xyz_m: np.ndarray) -> None:
        """Origin whose local NED offset of the GLOBAL_POSITION_INT position nearest in time
        (within 0.1 s, propagated by its velocity) is ``xyz_m``; Newton on the exact
        tangent-plane offset."""
        if not self._gpi_ring:
            return
        ring = np.array(self._gpi_ring)
        j = int(np.argmin(np.abs(ring[:, 0] - t_s)))
        dt = t_s - ring[j, 0]
        if abs(dt) > 0.1:
            return
        r_n, r_e = earth.radii_m(ring[j, 1])
        v = ring[j, 4:7]
        lat = ring[j, 1] + v[0] * dt / (r_n + ring[j, 3])
        lon = ring[j, 2] + v[1] * dt / ((r_e + ring[j, 3]) * math.cos(ring[j, 1]))
        h = ring[j, 3] - v[2] * dt
        o = np.array([lat - xyz_m[0] / (r_n + h), lon - xyz_m[1] / ((r_e + h) * math.cos(lat)), h + xyz_m[2]])
        for _ in range(4):
            d = earth.ned_offset_m(lat, lon, h, o[0], o[1], o[2]) - xyz_m
            r_n0, r_e0 = earth.radii_m(o[0])
            o = o + np.array([d[0] / (r_n0 + o[2]), d[1] / ((r_e0 + o[2]) * math.cos(o[0])), d[2]])
        self.origin_lla = (float(o[0]), float(o[1]), float(o[2]))
        self.origin_source = "inferred from GLOBAL_POSITION_INT"

    def _score_odometry(self, items: list[_Pending]) -> None:
        m = [p.msg for p in items]
        ck = self.checks["odometry"]
        for x in m:
            for key, value in (("frame_id", x.frame_id), ("child_frame_id", x.child_frame_id),
                               ("estimator_type", x.estimator_type)):
                ck[key][str(value)] = ck[key].get(str(value), 0) + 1
            q = getattr(x, "quality", None)
            if q is not None:
                ck["quality_min"] = q if ck["quality_min"] is None else min(ck["quality_min"], q)
                ck["quality_max"] = q if ck["quality_max"] is None else max(ck["quality_max"], q)
        t, keep, modes = self._prepare("odometry", items, np.array([x.time_usec * 1e-6 for x in m]))
        ok_frames = np.array([x.frame_id in _SUPPORTED_POSE_FRAMES and x.child_frame_id in _SUPPORTED_TWIST_FRAMES
                              for x in m])
        ck["unsupported_frame"] += int((~ok_frames).sum())
        for x, tt in zip(m, t):                         # reset_counter follows arrival order
            rc = x.reset_counter
            if self._last_reset is not None and rc != self._last_reset:
                ck["reset_counter_changes"].append({"t_s": float(tt), "from": self._last_reset, "to": rc})
            self._last_reset = rc
        keep &= ok_frames
        if not keep.any():
            return
        m = [x for x, k in zip(m, keep) if k]
        t, modes = t[keep], modes[keep]
        n = len(m)
        xyz = np.array([[x.x, x.y, x.z] for x in m], dtype=float)
        q = np.array([x.q for x in m], dtype=float)
        qn = np.linalg.norm(q, axis=1)
        ck["quat_not_unit"] += int((np.abs(qn - 1.0) > 1e-3).sum())
        C_est = quat_to_dcm(q / qn[:, None])
        v_msg = np.array([[x.vx, x.vy, x.vz] for x in m], dtype=float)
        body = np.array([x.child_frame_id == mavlink.MAV_FRAME_BODY_FRD for x in m])
        v_n = np.where(body[:, None], np.einsum("nij,nj->ni", C_est, v_msg), v_msg)
        rates = np.array([[x.rollspeed, x.pitchspeed, x.yawspeed] for x in m], dtype=float)
        st = self._truth(t)
        if self.origin_lla is None:
            self._infer_origin(float(t[0]), xyz[0])
        e_pos = np.full((n, 3), np.nan)
        if self.origin_lla is not None:
            lat0, lon0, h0 = self.origin_lla
            truth_local = earth.ned_offset_m(st.lat_rad, st.lon_rad, st.h_m, lat0, lon0, h0)
            e_pos = xyz - truth_local
            self._odometry_vs_global(t, xyz)
        e_vel = v_n - st.v_n_mps
        e_att = attitude_error_psi(C_est, st.C_nb)
        e_rate = rates - st.omega_ib_b_radps
        nees_pos = np.full(n, np.nan)
        nees_vel = np.full(n, np.nan)
        for i, x in enumerate(m):
            if not math.isfinite(x.pose_covariance[0]):
                ck["pose_cov_unknown"] += 1
            else:
                P = from_upper_triangle(x.pose_covariance)
                if not positive_definite(P):
                    ck["pose_cov_not_pd"] += 1
                elif np.isfinite(e_pos[i]).all():
                    nees_pos[i] = float(e_pos[i] @ np.linalg.solve(P[:3, :3], e_pos[i]))
            if not math.isfinite(x.velocity_covariance[0]):
                ck["vel_cov_unknown"] += 1
            else:
                V = from_upper_triangle(x.velocity_covariance)
                if not positive_definite(V):
                    ck["vel_cov_not_pd"] += 1
                else:
                    Pv = V[:3, :3]
                    if body[i]:
                        Pv = C_est[i] @ Pv @ C_est[i].T
                    nees_vel[i] = float(e_vel[i] @ np.linalg.solve(Pv, e_vel[i]))
        quality = np.array([getattr(x, "quality", 0) for x in m], dtype=float)
        sigma_h = np.array([math.sqrt(max(x.pose_covariance[0] + x.pose_covariance[6], 0.0) / 2.0)
                            if math.isfinite(x.pose_covariance[0]) else math.nan for x in m])
        # heading error (estimate - truth) is -psi_D: C_est = (I - [psi x]) C_true
        self._accumulate("odometry", t, modes, e_pos, e_vel, e_att, -e_att[:, 2], e_rate,
                         nees=(nees_pos, nees_vel), quality=quality, sigma_h=sigma_h)

    def _odometry_vs_global(self, t: np.ndarray, xyz: np.ndarray) -> None:
        if not self._gpi_ring:
            return
        ring = np.array(self._gpi_ring)
        j = np.clip(np.searchsorted(ring[:, 0], t), 0, len(ring) - 1)
        close = np.abs(ring[j, 0] - t) <= 0.02
        if not close.any():
            return
        r = ring[j[close]]
        lat0, lon0, h0 = self.origin_lla
        local = earth.ned_offset_m(r[:, 1], r[:, 2], r[:, 3], lat0, lon0, h0)
        local += r[:, 4:7] * (t[close] - r[:, 0])[:, None]
        d = float(np.max(np.linalg.norm(xyz[close] - local, axis=1)))
        ck = self.checks["odometry"]
        ck["odometry_vs_global_m"] = d if ck["odometry_vs_global_m"] is None else max(ck["odometry_vs_global_m"], d)

    def _accumulate(self, source, t, modes, e_pos, e_vel, e_att, e_yaw, e_rate, *, nees=None, quality=None,
                    sigma_h=None) -> None:
        """Add one batch of errors: position, velocity (N, 3) NED, attitude psi_n (N, 3)
        rad or None, heading (N,) rad or None, body rate (N, 3) rad/s or None."""
        n = len(t)
        nan = np.full(n, np.nan)
        metrics = {
            "pos_h_m": np.hypot(e_pos[:, 0], e_pos[:, 1]),
            "pos_v_m": -e_pos[:, 2],                        # up positive
            "vel_mps": np.linalg.norm(e_vel, axis=1),
            "vel_h_mps": np.hypot(e_vel[:, 0], e_vel[:, 1]),
            "att_deg": nan if e_att is None else np.degrees(np.linalg.norm(e_att, axis=1)),
            "yaw_deg": nan if e_yaw is None else np.degrees(e_yaw),
            "rate_dps": nan if e_rate is None else np.degrees(np.linalg.norm(e_rate, axis=1)),
        }
        pos_paper, vel_paper = ned_to_paper(e_pos), ned_to_paper(e_vel)
        for mode in ["all", *sorted(set(modes))]:
            sel = np.ones(n, bool) if mode == "all" else modes == mode
            g = self._groups.setdefault((source, mode), _Group())
            for k, v in metrics.items():
                g.stats[k].add(v[sel])
            g.pos_max_paper_m.add(pos_paper[sel])
            g.vel_max_paper_mps.add(vel_paper[sel])
            if nees is not None:
                g.nees_pos.add(np.sqrt(nees[0][sel]))
                g.nees_vel.add(np.sqrt(nees[1][sel]))
            ts = t[sel]
            if ts.size:
                if not np.isfinite(g.t_first_s):
                    g.t_first_s = float(ts[0])
                g.t_last_s = float(ts[-1])
        rows = np.column_stack([t, metrics["pos_h_m"], metrics["pos_v_m"], metrics["vel_mps"],
                                metrics["att_deg"], metrics["yaw_deg"],
                                nan if quality is None else quality, nan if sigma_h is None else sigma_h,
                                pos_paper])
        self._series[source].append(rows)
        self._series_rows[source] += n
        if self._series_rows[source] > self._series_cap:
            merged = np.concatenate(self._series[source])[::2]
            self._series[source] = [merged]
            self._series_rows[source] = len(merged)
        self.live[source] = {"t_s": float(t[-1]), "pos_h_m": float(metrics["pos_h_m"][-1]),
                             "pos_v_m": float(metrics["pos_v_m"][-1]), "vel_mps": float(metrics["vel_mps"][-1]),
                             "att_deg": float(metrics["att_deg"][-1]),
                             "quality": None if quality is None else int(quality[-1])}

    # --- output -----------------------------------------------------------------------
    def series(self, source: str) -> np.ndarray:
        """(N, 11) rows: t_s, pos_h_m, pos_v_m (up), vel_mps, att_deg, yaw_deg, quality,
        sigma_h_m (reported), pos error in paper axes x, y, z (m)."""
        parts = self._series[source]
        return np.concatenate(parts) if parts else np.empty((0, 11))

    def summary(self) -> dict:
        """The scoring part of the report (JSON-ready)."""
        scores: dict = {}
        for (source, mode), g in sorted(self._groups.items()):
            scores.setdefault(source, {"by_mode": {}})
            if mode == "all":
                scores[source]["all"] = g.as_dict()
            else:
                scores[source]["by_mode"][mode] = g.as_dict()
        age = {}
        for s, st in self.age.items():
            if st.n:
                mean = self._age_sum[s] / st.n
                age[s] = {"mean_s": mean, "max_s": st.max, "mean_wall_s": mean / self.speedup,
                          "max_wall_s": st.max / self.speedup}
        return {
            "axes": f"errors NED (estimate - truth); *_paper_*: {AXES_PAPER}",
            "received": dict(sorted(self.counts.items())),
            "peer_heartbeat": self.peer,
            "modes": self.modes,
            "statustext": list(self.statustext),
            "scores": scores,
            "checks": self.checks,
            "time_base": self.time_base,
            "age": age,
            "clock_map": {"pairs": self.clock_map.pairs, "slope_fc_per_peer": self.clock_map.slope},
            "origin": None if self.origin_lla is None else {
                "lat_deg": math.degrees(self.origin_lla[0]), "lon_deg": math.degrees(self.origin_lla[1]),
                "h_m": self.origin_lla[2], "source": self.origin_source},
        }


def json_ready(obj):
    """``obj`` with NaN/inf floats as None and numpy scalars as Python numbers."""
    if isinstance(obj, dict):
        return {str(k): json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def write_json(report: dict, path: Path) -> Path:
    """``report`` as indented JSON at ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(json_ready(report), indent=2, allow_nan=False) + "\n")
    return path


_MODE_COLOURS = {"align": "0.6", "inertial": "tab:orange", "gnss": "tab:green", "rvs": "tab:blue",
                 "unknown": "0.85"}


def write_plot(scorer: Scorer, path: Path, *, title: str, t_end_s: float,
               gnss_lost_s: float | None = None) -> Path:
    """PNG of the errors over time (time from the start of motion), the reported quality
    and horizontal sigma, with the mode timeline as coloured bands."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t0 = scorer.motion_start_s
    fig, axes = plt.subplots(5, 1, figsize=(11, 13), sharex=True)
    panels = [(1, "horizontal position error, m", True), (2, "vertical position error (up), m", False),
              (3, "velocity error |dv|, m/s", True), (4, "attitude error |psi| (ODOMETRY), deg", True),
              (6, "ODOMETRY quality (0-100)", False)]
    styles = {"global_position_int": ("GLOBAL_POSITION_INT", "k"), "odometry": ("ODOMETRY", "tab:red"),
              "gps_input": ("GPS_INPUT", "tab:purple")}
    for ax, (col, label, log) in zip(axes, panels):
        for src in SOURCES:
            rows = scorer.series(src)
            if not len(rows) or not np.isfinite(rows[:, col]).any():
                continue
            y = np.maximum(np.abs(rows[:, col]), 1e-3) if log else rows[:, col]
            ax.plot(rows[:, 0] - t0, y, lw=0.8, color=styles[src][1], label=styles[src][0])
            if col == 1 and src == "odometry" and np.isfinite(rows[:, 7]).any():
                ax.plot(rows[:, 0] - t0, rows[:, 7], lw=0.8, ls="--", color="tab:red",
                        label="ODOMETRY reported sigma_h")
        if log:
            ax.set_yscale("log")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
    # mode bands
    changes = [(m["t_s"], m["mode"]) for m in scorer.modes if m["t_s"] is not None]
    seen = set()
    for i, (ts, mode) in enumerate(changes):
        te = changes[i + 1][0] if i + 1 < len(changes) else t_end_s
        for ax in axes:
            ax.axvspan(ts - t0, te - t0, color=_MODE_COLOURS.get(mode, "0.9"), alpha=0.12, lw=0,
                       label=f"mode {mode}" if ax is axes[0] and mode not in seen else None)
        seen.add(mode)
    if gnss_lost_s is not None:
        for ax in axes:
            ax.axvline(gnss_lost_s - t0, color="k", ls=":", lw=1.0)
        axes[0].text(gnss_lost_s - t0, 1.0, " GNSS lost", transform=axes[0].get_xaxis_transform(),
                     va="top", fontsize=8)
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(loc="upper left", fontsize=7, ncol=3)
    axes[-1].set_xlabel("time from start of motion, s")
    axes[0].set_title(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _lat_lon_rad(msgs):
    """Latitude and longitude (rad) of MAVLink messages carrying them in degE7."""
    return (np.radians([x.lat * 1e-7 for x in msgs]), np.radians([x.lon * 1e-7 for x in msgs]))
