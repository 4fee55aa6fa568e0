"""ArduPilot DataFlash ``.bin`` logs (pymavlink's ``DFReader``) -> samples and references.

Records used (field units as ArduPilot logs them):

- ``IMU``/``IMU2``/``IMU3`` (or ``IMU`` with an instance field ``I``): ``GyrX/Y/Z`` rad/s
  and ``AccX/Y/Z`` m/s^2 in the autopilot body frame (FRD) -> :class:`ImuSample` rates,
  source ``df/IMU:<instance>``; ``dt_s`` is the step of the record time. ``GyHlt``/``AcHlt``
  (when logged) = 0 marks the sample invalid.
- ``GPS``/``GPS2`` (or ``I``): ``Lat``/``Lng`` deg, ``Alt`` m MSL, ``Spd`` m/s, ``GCrs`` deg,
  ``VZ`` m/s (down positive), ``Status`` (= MAVLink GPS_FIX_TYPE), ``NSats``, ``HDop`` ->
  :class:`GnssFix`, source ``df/GPS:<instance>``. Accuracy from the matching ``GPA`` record
  (``HAcc``, ``VAcc``, ``SAcc``) when logged (the receiver's own accuracy estimate); without
  GPA none, unless asked for one from ``HDop * uere_m / sqrt(2)`` per axis (a guess from
  the geometry, not the receiver's estimate: the fusion core would take it as one).
- ``RFND``: ``Dist`` (or ``Dist1``) m, ``Orient`` (25 = down), ``Stat`` (4 = good) ->
  :class:`RadarAltitude`.
- The autopilot's solution: ``ATT`` (Roll, Pitch, Yaw deg) -> ``autopilot_attitude``;
  ``XKF1``/``NKF1``/``EKF1`` (VN, VE, VD m/s; core ``C`` = 0 when logged) ->
  ``autopilot_velocity``; ``POS`` (Lat, Lng deg, Alt m MSL) -> ``autopilot_position``,
  or without POS the EKF's PN, PE, PD (m) about an origin fitted to the GPS.
  Without any EKF record, or with ``AHRS_EKF_USE = 0`` (the EKF ran beside the DCM,
  which the autopilot flew on), ATT is the DCM's, which reports the vehicle body frame
  turned from the IMU frame by AHRS_TRIM_X/Y/Z; the series says so in its ``attrs``.

Record time: ``TimeUS`` (us) or ``TimeMS`` (ms) of the boot clock; old GPS records (whose
``TimeMS`` is GPS time of week) carry the boot time in ``T`` (ms).
"""
from __future__ import annotations

import contextlib
import io
import math
import os
import sys
from pathlib import Path

import numpy as np
from pymavlink import DFReader

from drivers.counters import Counters, Reason
from drivers.samples import GnssFix, ImuSample, RadarAltitude, Sample
from drivers.validation import Limits, admit

from . import LogData, gps_reference, reference_from_rows, sort_samples

SOURCE = "df"
_ROTATION_PITCH_270 = 25          # MAV_SENSOR_ROTATION_PITCH_270: looking down
_RANGEFINDER_GOOD = 4             # RangeFinder::Status::Good
_EKF_TYPES = ("XKF1", "NKF1", "EKF1")
_GPS_2D_FIX, _GPS_3D_FIX = 2, 3   # GPS.Status, numbered as MAVLink's GPS_FIX_TYPE
_HDOP_UNKNOWN = 99.0              # an HDop at or above this is taken as none (no sigma from it)


def _field(m, name, default=None):
    """Field ``name`` of a DFReader message, ``default`` when the format lacks it."""
    return getattr(m, name) if name in m.get_fieldnames() else default


def record_time_s(m) -> float | None:
    """Boot-clock time of a record, s (None when it has no time field)."""
    names = m.get_fieldnames()
    if "TimeUS" in names:
        return m.TimeUS * 1e-6
    if m.get_type() in ("GPS", "GPS2") and "T" in names:
        return m.T * 1e-3
    if "TimeMS" in names:
        return m.TimeMS * 1e-3
    return None


def _instance(m, base: str) -> int:
    i = _field(m, "I", _field(m, "Instance"))
    if i is not None:
        return int(i)
    suffix = m.get_type()[len(base):]
    return int(suffix) - 1 if suffix.isdigit() else 0


class _DataflashDecoder:
    """Maps DataFlash records to samples and reference rows (one pass, then ``finish``)."""

    def __init__(self, geoid_undulation_m: float, uere_m: float | None, limits: Limits,
                 counters: Counters):
        self.geoid_undulation_m = geoid_undulation_m
        self.uere_m = uere_m
        self.limits = limits
        self.counters = counters
        self.samples: list[Sample] = []
        self.gps_rows: list[tuple] = []          # (instance, t_s, message) until GPA is known
        self.gpa: dict[tuple[int, float], tuple] = {}
        self.att_rows: list[tuple] = []
        self.ekf_rows: dict[str, list[tuple]] = {k: [] for k in _EKF_TYPES}
        self.ekf_pos_rows: dict[str, list[tuple]] = {k: [] for k in _EKF_TYPES}   # PN PE PD
        self.pos_rows: list[tuple] = []
        self.params: dict[str, float] = {}
        self.messages: list[str] = []
        self._last_imu_t: dict[str, float] = {}

    def handle(self, m) -> None:
        kind = m.get_type()
        base = kind.rstrip("0123456789")
        if kind == "PARM":
            self.params[str(m.Name)] = float(m.Value)
            return
        if kind == "MSG":
            self.messages.append(str(m.Message))
            return
        t = record_time_s(m)
        if t is None:
            return
        if base == "IMU":
            self._imu(m, t)
        elif base == "GPS":
            self.gps_rows.append((_instance(m, "GPS"), t, m))
        elif base == "GPA":
            self.gpa[(_instance(m, "GPA"), t)] = (_field(m, "HAcc"), _field(m, "VAcc"),
                                                 _field(m, "SAcc"))
        elif kind == "RFND":
            self._rangefinder(m, t)
        elif kind == "ATT":
            self.att_rows.append((t, math.radians(m.Roll), math.radians(m.Pitch),
                                  math.radians(m.Yaw)))
        elif kind in _EKF_TYPES:
            if _field(m, "C", 0) == 0:
                self.ekf_rows[kind].append((t, m.VN, m.VE, m.VD))
                pn, pe, pd = _field(m, "PN"), _field(m, "PE"), _field(m, "PD")
                if None not in (pn, pe, pd):
                    self.ekf_pos_rows[kind].append((t, float(pn), float(pe), float(pd)))
        elif kind == "POS":
            self.pos_rows.append((t, math.radians(m.Lat), math.radians(m.Lng),
                                  m.Alt + self.geoid_undulation_m))

    def _imu(self, m, t: float) -> None:
        src = f"{SOURCE}/IMU:{_instance(m, 'IMU')}"
        last = self._last_imu_t.get(src)
        self._last_imu_t[src] = t
        healthy = _field(m, "GyHlt", 1) != 0 and _field(m, "AcHlt", 1) != 0
        sample = ImuSample(
            t_device_s=t, t_rx_s=t, source=src, valid=healthy,
            omega_b_radps=(float(m.GyrX), float(m.GyrY), float(m.GyrZ)),
            f_b_mps2=(float(m.AccX), float(m.AccY), float(m.AccZ)),
            dt_s=t - last if last is not None and t > last else None)
        admit(self.samples, sample, self.limits, self.counters)

    def _gps(self, instance: int, t: float, m) -> None:
        status = int(m.Status)
        speed, course = float(m.Spd), math.radians(float(m.GCrs))
        vz = _field(m, "VZ")
        h_msl = float(m.Alt)
        hacc, vacc, sacc = self.gpa.get((instance, t), (None, None, None))
        hdop = _field(m, "HDop")
        sigma_h = (float(hacc) if hacc else float(hdop) * self.uere_m / math.sqrt(2.0)
                   if self.uere_m is not None and hdop and hdop < _HDOP_UNKNOWN else None)
        fix = GnssFix(
            t_device_s=t, t_rx_s=t, source=f"{SOURCE}/GPS:{instance}", valid=status >= _GPS_3D_FIX,
            lat_rad=math.radians(float(m.Lat)), lon_rad=math.radians(float(m.Lng)),
            h_m=h_msl + self.geoid_undulation_m, h_msl_m=h_msl,
            v_ned_mps=(speed * math.cos(course), speed * math.sin(course),
                       None if vz is None else float(vz)),
            sigma_h_m=sigma_h, sigma_v_m=float(vacc) if vacc else None,
            sigma_vel_mps=float(sacc) if sacc else None, fix_type=status,
            num_sats=int(_field(m, "NSats", 0)) or None, ready=status >= _GPS_2D_FIX, t_valid_s=t)
        admit(self.samples, fix, self.limits, self.counters)

    def _rangefinder(self, m, t: float) -> None:
        src = f"{SOURCE}/RFND:{_instance(m, 'RFND')}"
        orient = _field(m, "Orient", _ROTATION_PITCH_270)
        if orient != _ROTATION_PITCH_270:
            self.counters.reject(src, Reason.WRONG_ORIENTATION)
            return
        dist = _field(m, "Dist", _field(m, "Dist1"))
        if dist is None:
            return
        status = _field(m, "Stat", _RANGEFINDER_GOOD)
        sample = RadarAltitude(t_device_s=t, t_rx_s=t, source=src,
                               valid=status == _RANGEFINDER_GOOD, height_m=float(dist))
        admit(self.samples, sample, self.limits, self.counters)

    def finish(self, path: Path) -> LogData:
        for instance, t, m in self.gps_rows:
            self._gps(instance, t, m)
        time_of = lambda s: s.t_device_s  # noqa: E731 - the DataFlash timeline
        samples = sort_samples(self.samples, time_of)
        reference = {}
        gps_fixes = [s for s in samples if isinstance(s, GnssFix) and s.source.endswith(":0")]
        if (g := gps_reference(gps_fixes, time_of)) is not None:
            reference["gps"] = g
        ekf = next((k for k in _EKF_TYPES if self.ekf_rows[k]), None)
        att_attrs = {"frame": "imu"}
        # ATT is the DCM's (of the vehicle frame) without an EKF, and with one that the
        # autopilot does not fly on (AHRS_EKF_USE = 0, ArduPilot 3.1-3.3)
        if ekf is None or self.params.get("AHRS_EKF_USE", 1.0) == 0.0:
            att_attrs = {"frame": "vehicle", "trim_rad": tuple(
                self.params.get(f"AHRS_TRIM_{a}", 0.0) for a in "XYZ")}
        position = reference_from_rows("autopilot_position", "POS", self.pos_rows)
        if position is None and ekf is not None and "gps" in reference:
            position = _ekf_position(ekf, self.ekf_pos_rows[ekf], reference["gps"])
        series = [
            reference_from_rows("autopilot_attitude", "ATT", self.att_rows, att_attrs),
            reference_from_rows("autopilot_velocity", ekf or "", self.ekf_rows.get(ekf, [])),
            position,
        ]
        reference.update({s.name: s for s in series if s is not None})
        firmware = next((msg for msg in self.messages
                         if msg.startswith(("ArduCopter", "APM:", "ArduPlane", "ArduRover",
                                            "ArduSub"))), None)
        meta = {"format": "dataflash", "firmware": firmware, "params": self.params,
                "vehicle": _vehicle(firmware),
                "autopilot_estimator": ("DCM" if att_attrs["frame"] == "vehicle" else ekf),
                "gnss_antenna_b_m": tuple(self.params.get(f"GPS_POS1_{a}",
                                                          self.params.get(f"GPS_POS_{a}", 0.0))
                                          for a in "XYZ")}
        return LogData(path, "dataflash", "device", samples, reference, self.counters, meta)


_EARTH_RADIUS_M = 6378137.0


def _ekf_position(ekf: str, rows: list[tuple], gps) -> object | None:
    """The autopilot's position from its EKF's PN, PE, PD (m from the EKF's origin) where
    the log has no POS: the origin (not logged without ORGN) is placed where the EKF's
    track sits on the GPS's, the median of GPS minus EKF over the GPS epochs (a local
    tangent plane at the first fix; the series' ``attrs`` say so). Columns as POS."""
    if len(rows) < 2 or len(gps) < 2:
        return None
    a = np.asarray(rows, float)
    a = a[np.argsort(a[:, 0], kind="stable")]
    lat0, lon0, h0 = float(gps["lat_rad"][0]), float(gps["lon_rad"][0]), float(gps["h_m"][0])
    k_e = _EARTH_RADIUS_M * math.cos(lat0)
    g_ned = np.column_stack([(gps["lat_rad"] - lat0) * _EARTH_RADIUS_M,
                             (gps["lon_rad"] - lon0) * k_e, h0 - gps["h_m"]])
    inside = (gps.t_s >= a[0, 0]) & (gps.t_s <= a[-1, 0])
    if not inside.any():
        return None
    e_ned = np.column_stack([np.interp(gps.t_s[inside], a[:, 0], a[:, k]) for k in (1, 2, 3)])
    origin = np.median(g_ned[inside] - e_ned, axis=0)
    ned = a[:, 1:] + origin
    out = [(t, lat0 + n / _EARTH_RADIUS_M, lon0 + e / k_e, h0 - d)
           for t, (n, e, d) in zip(a[:, 0], ned)]
    return reference_from_rows("autopilot_position", f"{ekf} PN/PE/PD", out,
                               {"origin": "fitted to GPS (median offset): the EKF's own "
                                          "origin is not logged"})


def _vehicle(firmware: str | None) -> str | None:
    """The vehicle class from the firmware banner (ArduCopter: multirotor, unless Heli)."""
    if firmware is None:
        return None
    if firmware.startswith(("ArduCopter", "APM:Copter")):
        return "other" if "heli" in firmware.lower() else "multirotor"
    return "fixed_wing" if firmware.startswith("ArduPlane") else "other"


@contextlib.contextmanager
def _quiet_stderr():
    """Standard error silenced, Python's and the file descriptor's alike (pymavlink's
    compiled indexer writes "bad header" lines to fd 2 for every byte it skips)."""
    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        with contextlib.redirect_stderr(io.StringIO()):
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def read_dataflash(path, *, geoid_undulation_m: float = 0.0, uere_m: float | None = None,
                   limits: Limits = Limits(), counters: Counters | None = None) -> LogData:
    """Decode an ArduPilot DataFlash ``.bin`` log.

    ``geoid_undulation_m``: added to the logged MSL heights (GPS, POS) to give ellipsoidal
    heights; ``uere_m``: 1-sigma user-equivalent range error (m) for a horizontal sigma from
    HDOP when the log has no GPA accuracy (default None: no sigma); ``limits``: plausibility limits of the samples.
    Bytes skipped between records (corruption) count as ``garbage_bytes`` of source
    ``df``; a record cut short at the end as ``truncated``."""
    p = Path(path)
    counters = counters if counters is not None else Counters()
    dec = _DataflashDecoder(geoid_undulation_m, uere_m, limits, counters)
    with _quiet_stderr():                                # DFReader prints what it skips
        reader = DFReader.DFReader_binary(str(p), zero_time_base=False)
        end = 0
        while True:
            before = reader.offset
            try:
                m = reader.recv_msg()
            except Exception:                                 # noqa: BLE001 - corrupt tail
                counters.reject(SOURCE, Reason.TRUNCATED)
                break
            if m is None:
                break
            end = reader.offset
            skipped = end - before - m.fmt.len
            if skipped > 0:
                counters.reject(SOURCE, Reason.GARBAGE_BYTES, skipped)
            try:
                dec.handle(m)
            except (AttributeError, TypeError, ValueError, OverflowError):
                counters.reject(SOURCE, Reason.OUT_OF_RANGE)
        tail = reader.data_len - end
        reader.close()
    if tail > 0:
        counters.reject(SOURCE, Reason.TRUNCATED)
        counters.reject(SOURCE, Reason.GARBAGE_BYTES, tail)
    return dec.finish(p)
