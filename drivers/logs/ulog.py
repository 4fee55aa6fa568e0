"""PX4 ULog (``.ulg``) logs (pyulog) -> samples and references.

Topics used (PX4 field names and units):

- ``sensor_combined``: ``timestamp`` us (boot clock), ``gyro_rad[0..2]`` rad/s,
  ``accelerometer_m_s2[0..2]`` m/s^2 (body FRD; the accelerometer sample time is
  ``timestamp + accelerometer_timestamp_relative``, the gyro's is taken for both) ->
  :class:`ImuSample` rates, source ``ulog/sensor_combined:<multi id>``.
- ``vehicle_gps_position`` (older PX4) or ``sensor_gps``: ``lat``/``lon`` 1e-7 deg and
  ``alt``/``alt_ellipsoid`` mm, or ``latitude_deg``/``longitude_deg`` and
  ``altitude_msl_m``/``altitude_ellipsoid_m`` (newer); ``vel_n/e/d_m_s``, ``vel_ned_valid``,
  ``eph``/``epv`` m, ``s_variance_m_s`` (speed accuracy, m/s), ``fix_type``,
  ``satellites_used`` -> :class:`GnssFix`, source ``ulog/<topic>:<multi id>``. The
  ellipsoidal height is PX4's own when logged (non-zero), else MSL + geoid undulation.
- The autopilot's solution: ``vehicle_attitude`` ``q[0..3]`` (w, x, y, z; FRD -> NED) ->
  ``autopilot_attitude``; ``vehicle_global_position`` (lat, lon deg, alt m MSL) ->
  ``autopilot_position``; ``vehicle_local_position`` (vx, vy, vz m/s NED) ->
  ``autopilot_velocity``.

pyulog resynchronises over corrupt data itself; a log it flags as corrupt counts one
``truncated`` of source ``ulog``, each logged dropout one ``lost_frames``.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from drivers.counters import Counters, Reason
from drivers.samples import GnssFix, ImuSample, Sample
from drivers.validation import Limits, admit

from . import LogData, gps_reference, reference_from_rows, sort_samples, vehicle_from_mav_type

SOURCE = "ulog"
TOPICS = ("sensor_combined", "vehicle_gps_position", "sensor_gps", "vehicle_attitude",
          "vehicle_global_position", "vehicle_local_position")
_FIX_2D, _FIX_3D = 2, 3           # PX4 fix_type, numbered as MAVLink's GPS_FIX_TYPE


def _col(d: dict, *names, default=None):
    """First of the columns ``names`` present in a topic's data dict."""
    for n in names:
        if n in d:
            return np.asarray(d[n])
    return default


def euler_from_quat_wxyz(q: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (rad, ZYX) of unit quaternions ``q`` (N, 4) scalar first, FRD->NED."""
    w, x, y, z = (q[:, k] for k in range(4))
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def _imu_samples(d: dict, src: str, limits: Limits, counters: Counters, out: list[Sample]) -> None:
    t = np.asarray(d["timestamp"], dtype=float) * 1e-6
    w = np.stack([np.asarray(d[f"gyro_rad[{k}]"], float) for k in range(3)], axis=-1)
    f = np.stack([np.asarray(d[f"accelerometer_m_s2[{k}]"], float) for k in range(3)], axis=-1)
    last = None
    for i in range(len(t)):
        ti = float(t[i])
        sample = ImuSample(t_device_s=ti, t_rx_s=ti, source=src,
                           omega_b_radps=tuple(map(float, w[i])), f_b_mps2=tuple(map(float, f[i])),
                           dt_s=ti - last if last is not None and ti > last else None)
        last = ti
        admit(out, sample, limits, counters)


def _gps_samples(d: dict, src: str, geoid_undulation_m: float, limits: Limits,
                 counters: Counters, out: list[Sample]) -> None:
    t = np.asarray(d["timestamp"], dtype=float) * 1e-6
    lat = _col(d, "latitude_deg")
    lat = np.asarray(lat, float) if lat is not None else np.asarray(d["lat"], float) * 1e-7
    lon = _col(d, "longitude_deg")
    lon = np.asarray(lon, float) if lon is not None else np.asarray(d["lon"], float) * 1e-7
    h_msl = _col(d, "altitude_msl_m")
    h_msl = np.asarray(h_msl, float) if h_msl is not None else np.asarray(d["alt"], float) * 1e-3
    h_ell = _col(d, "altitude_ellipsoid_m")
    if h_ell is None and "alt_ellipsoid" in d:
        h_ell = np.asarray(d["alt_ellipsoid"], float) * 1e-3
    vel = [_col(d, f"vel_{a}_m_s") for a in "ned"]
    vel_valid = _col(d, "vel_ned_valid", default=np.ones(len(t), bool))
    eph, epv = _col(d, "eph"), _col(d, "epv")
    s_acc = _col(d, "s_variance_m_s")
    fix = _col(d, "fix_type", default=np.zeros(len(t), int))
    sats = _col(d, "satellites_used")
    for i in range(len(t)):
        if h_ell is not None and h_ell[i] != 0.0:
            h = float(h_ell[i])
        else:
            h = float(h_msl[i]) + geoid_undulation_m
        v = None
        if vel[0] is not None and bool(vel_valid[i]):
            v = (float(vel[0][i]), float(vel[1][i]), float(vel[2][i]))
        ti, ft = float(t[i]), int(fix[i])
        sample = GnssFix(
            t_device_s=ti, t_rx_s=ti, source=src, valid=ft >= _FIX_3D,
            lat_rad=math.radians(float(lat[i])), lon_rad=math.radians(float(lon[i])), h_m=h,
            h_msl_m=float(h_msl[i]), v_ned_mps=v,
            sigma_h_m=float(eph[i]) / math.sqrt(2.0) if eph is not None else None,
            sigma_v_m=float(epv[i]) if epv is not None else None,
            sigma_vel_mps=float(s_acc[i]) if s_acc is not None else None,
            fix_type=ft, num_sats=int(sats[i]) if sats is not None else None,
            ready=ft >= _FIX_2D, t_valid_s=ti)
        admit(out, sample, limits, counters)


def read_ulog(path, *, geoid_undulation_m: float = 0.0, limits: Limits = Limits(),
              counters: Counters | None = None) -> LogData:
    """Decode a PX4 ``.ulg`` log. ``geoid_undulation_m`` is added to MSL heights where PX4
    logged no ellipsoidal height; ``limits``: plausibility limits of the samples."""
    from pyulog import ULog
    from pyulog.core import ULogException

    p = Path(path)
    counters = counters if counters is not None else Counters()
    try:
        ulog = ULog(str(p), list(TOPICS))
    except ULogException as exc:
        raise ValueError(f"{p}: not a readable ULog file: {exc}") from exc
    if ulog.file_corruption:
        counters.reject(SOURCE, Reason.TRUNCATED)
    if ulog.dropouts:
        counters.reject(SOURCE, Reason.LOST_FRAMES, len(ulog.dropouts))
    samples: list[Sample] = []
    reference = {}
    gps_topic = None
    for ds in sorted(ulog.data_list, key=lambda x: (x.name, x.multi_id)):
        d, src = ds.data, f"{SOURCE}/{ds.name}:{ds.multi_id}"
        t = np.asarray(d["timestamp"], dtype=float) * 1e-6
        if ds.name == "sensor_combined":
            _imu_samples(d, src, limits, counters, samples)
        elif ds.name in ("vehicle_gps_position", "sensor_gps"):
            if gps_topic is None or (ds.name == "vehicle_gps_position" and ds.multi_id == 0):
                gps_topic = src
            _gps_samples(d, src, geoid_undulation_m, limits, counters, samples)
        elif ds.name == "vehicle_attitude" and ds.multi_id == 0:
            q = np.stack([np.asarray(d[f"q[{k}]"], float) for k in range(4)], axis=-1)
            e = euler_from_quat_wxyz(q)
            rows = list(zip(t, e[:, 0], e[:, 1], e[:, 2]))
            reference["autopilot_attitude"] = reference_from_rows(
                "autopilot_attitude", ds.name, rows, {"frame": "imu"})
        elif ds.name == "vehicle_global_position" and ds.multi_id == 0:
            h = np.asarray(d["alt"], float) + geoid_undulation_m
            rows = list(zip(t, np.radians(np.asarray(d["lat"], float)),
                            np.radians(np.asarray(d["lon"], float)), h))
            reference["autopilot_position"] = reference_from_rows("autopilot_position",
                                                                  ds.name, rows)
            if "vel_n" in d and "autopilot_velocity" not in reference:
                rows = list(zip(t, d["vel_n"], d["vel_e"], d["vel_d"]))
                reference["autopilot_velocity"] = reference_from_rows("autopilot_velocity",
                                                                      ds.name, rows)
        elif ds.name == "vehicle_local_position" and ds.multi_id == 0 and "vx" in d:
            rows = list(zip(t, d["vx"], d["vy"], d["vz"]))
            reference["autopilot_velocity"] = reference_from_rows("autopilot_velocity",
                                                                  ds.name, rows)
    time_of = lambda s: s.t_device_s  # noqa: E731 - the ULog timeline (boot clock)
    samples = sort_samples(samples, time_of)
    fixes = [s for s in samples if isinstance(s, GnssFix) and s.source == gps_topic]
    if (g := gps_reference(fixes, time_of)) is not None:
        reference["gps"] = g
    reference = {k: v for k, v in reference.items() if v is not None}
    info = ulog.msg_info_dict
    params = dict(ulog.initial_parameters)
    meta = {"format": "ulog", "params": params, "vehicle": vehicle_from_mav_type(
                params.get("MAV_TYPE")),
            "firmware": " ".join(str(info[k]) for k in ("sys_name", "ver_sw") if k in info) or None}
    return LogData(p, "ulog", "device", samples, reference, counters, meta)
