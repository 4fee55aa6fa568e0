"""MAVLink telemetry logs (``.tlog``) -> samples and references, through the live codec.

A tlog is a sequence of records: an 8-byte big-endian receive timestamp (us since 1970)
followed by one MAVLink 1 or 2 frame, as written by pymavlink, MAVProxy, Mission Planner
and QGroundControl. Each frame is handed whole to :class:`drivers.codecs.mavlink.MavlinkCodec`
(the daemon's own MAVLink decoder: CRC, plausibility limits, message mapping of
HIGHRES_IMU / SCALED_IMU* / RAW_IMU, GPS_RAW_INT / GPS2_RAW / GPS_INPUT, DISTANCE_SENSOR,
OPTICAL_FLOW, TIMESYNC) with the record timestamp as ``t_rx_s``; its counters (``crc``,
``garbage_bytes``, ``lost_frames``, ``ignored``, ...) are the log's counters under source
``tlog``. Bytes between records that do not form one (corrupt chunks) are skipped up to
the next plausible record and counted as ``garbage_bytes`` of source ``tlog/file``.

The timeline of a tlog is the receive time (``LogData.timeline == "rx"``): the autopilot's
own clock restarts when it reboots and GPS_RAW_INT carries no usable device time before a
fix, while the receive time runs on. The autopilot's solution: ``GLOBAL_POSITION_INT``
(lat, lon 1e-7 deg, alt mm MSL, vx/vy/vz cm/s NED) -> ``autopilot_position`` and
``autopilot_velocity``; ``ATTITUDE`` (rad) -> ``autopilot_attitude``; ``PARAM_VALUE``
records fill ``meta["params"]``.
"""
from __future__ import annotations

import math
import struct
from collections.abc import Callable
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.codecs.mavlink import MavlinkCodec, MavlinkConfig, frame_length
from drivers.counters import Counters, Reason
from drivers.samples import GnssFix
from drivers.validation import Limits

from . import LogData, gps_reference, reference_from_rows, sort_samples, vehicle_from_mav_type

SOURCE = "tlog"
FILE_SOURCE = "tlog/file"        # record-level counts (bytes between records), apart from
                                 # the codec's own under SOURCE
_STX_V1, _STX_V2 = 0xFE, 0xFD
_TIMESTAMP_LEN = 8                # bytes of a record's big-endian receive time (us)
_MAX_TIMESTAMP_STEP_S = 3 * 24 * 3600.0      # as pymavlink: a jump beyond this is garbage
_REFERENCE_IDS = {mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink.MAVLINK_MSG_ID_ATTITUDE,
                  mavlink.MAVLINK_MSG_ID_PARAM_VALUE, mavlink.MAVLINK_MSG_ID_HEARTBEAT}


def _frame_at(buf: bytes, i: int) -> tuple[int, int] | None:
    """(frame length, message id) of a whole MAVLink frame starting at ``buf[i]``, or None."""
    if i >= len(buf):
        return None
    stx = buf[i]
    if stx != _STX_V1 and stx != _STX_V2:
        return None
    length = frame_length(buf, i)
    if length <= 0 or i + length > len(buf):
        return None
    msgid = buf[i + 5] if stx == _STX_V1 else buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16
    return length, msgid


def _crc_ok(frame: bytes, mav: mavlink.MAVLink) -> bool:
    try:
        mav.decode(bytearray(frame))
    except mavlink.MAVError:
        return False
    return True


def split_tlog(buf: bytes, on_skip: Callable[[int, bool], None]):
    """Yield ``(t_rx_s, message id, frame bytes)`` of the records of a tlog image, ``t_rx_s``
    the record's receive time (s since 1970). A record is plausible when its frame header
    is well formed and its timestamp lies within three days of the previous record's; the
    first record, when the next one is plausible too or its own frame passes the CRC check.
    Bytes that start no plausible record are skipped; ``on_skip(n_bytes, corrupt)`` reports
    each run of them, once: ``corrupt`` is True for a run the scan stepped over to the next
    plausible record (a corrupt chunk; bytes left at the end join it), False for the bytes
    after the last record too few to hold one."""
    i, n, last_t = 0, len(buf), None
    skipped = 0
    mav = mavlink.MAVLink(None)
    while i + _TIMESTAMP_LEN < n:
        t = struct.unpack_from(">Q", buf, i)[0] * 1e-6
        frame = _frame_at(buf, i + _TIMESTAMP_LEN)
        ok = frame is not None
        if ok and last_t is None:                      # anchor the first record on the next
            j = i + _TIMESTAMP_LEN + frame[0]
            nxt = _frame_at(buf, j + _TIMESTAMP_LEN) if j + _TIMESTAMP_LEN < n else None
            ok = j >= n or (nxt is not None and abs(
                struct.unpack_from(">Q", buf, j)[0] * 1e-6 - t) <= _MAX_TIMESTAMP_STEP_S)
            ok = ok or _crc_ok(buf[i + _TIMESTAMP_LEN:j], mav)
        elif ok:
            ok = abs(t - last_t) <= _MAX_TIMESTAMP_STEP_S
        if not ok:
            i += 1
            skipped += 1
            continue
        if skipped:
            on_skip(skipped, True)
            skipped = 0
        length, msgid = frame
        start = i + _TIMESTAMP_LEN
        yield t, msgid, buf[start:start + length]
        last_t = t
        i = start + length
    tail = max(n - i, 0)
    if skipped or tail:
        on_skip(skipped + tail, bool(skipped))


def tlog_records(buf: bytes, counters: Counters):
    """Yield ``(t_rx_s, message id, frame bytes)`` of the records of a tlog image (see
    :func:`split_tlog`); skipped bytes are counted as ``garbage_bytes`` of ``tlog/file``."""
    return split_tlog(buf, lambda nbytes, _corrupt: counters.reject(
        FILE_SOURCE, Reason.GARBAGE_BYTES, nbytes))


def read_tlog(path, *, geoid_undulation_m: float = 0.0, limits: Limits = Limits(),
              mavlink_config: MavlinkConfig | None = None,
              counters: Counters | None = None) -> LogData:
    """Decode a MAVLink ``.tlog``. ``geoid_undulation_m`` is added to MSL heights (GPS,
    GLOBAL_POSITION_INT) unless ``mavlink_config`` is given (then its own undulation
    applies to the samples); ``limits``: plausibility limits of the samples."""
    p = Path(path)
    counters = counters if counters is not None else Counters()
    cfg = mavlink_config or MavlinkConfig(geoid_undulation_m=geoid_undulation_m)
    codec = MavlinkCodec(SOURCE, config=cfg, limits=limits, counters=counters)
    mav = mavlink.MAVLink(None)
    samples, pos_rows, vel_rows, att_rows = [], [], [], []
    params: dict[str, float] = {}
    mav_type = None                                    # of the first autopilot heartbeat
    buf = p.read_bytes()
    for t, msgid, frame in tlog_records(buf, counters):
        samples.extend(codec.feed(frame, t))
        if msgid not in _REFERENCE_IDS:
            continue
        try:
            m = mav.decode(bytearray(frame))
        except mavlink.MAVError:
            continue                                   # counted by the codec (crc)
        kind = m.get_type()
        if kind == "GLOBAL_POSITION_INT":
            if m.lat == 0 and m.lon == 0:
                continue                               # no position yet
            pos_rows.append((t, math.radians(m.lat * 1e-7), math.radians(m.lon * 1e-7),
                             m.alt * 1e-3 + cfg.geoid_undulation_m))
            vel_rows.append((t, m.vx * 1e-2, m.vy * 1e-2, m.vz * 1e-2))
        elif kind == "ATTITUDE":
            att_rows.append((t, m.roll, m.pitch, m.yaw))
        elif kind == "PARAM_VALUE":
            params[m.param_id.rstrip("\x00")] = float(m.param_value)
        elif (kind == "HEARTBEAT" and mav_type is None
              and m.autopilot != mavlink.MAV_AUTOPILOT_INVALID):
            mav_type = m.type
    time_of = lambda s: s.t_rx_s  # noqa: E731 - the tlog timeline
    samples = sort_samples(samples, time_of)
    reference = {}
    gnss = [s for s in samples if isinstance(s, GnssFix)]
    first_gnss = gnss[0].source if gnss else None
    if (g := gps_reference([s for s in gnss if s.source == first_gnss], time_of)) is not None:
        reference["gps"] = g
    for s in (reference_from_rows("autopilot_attitude", "ATTITUDE", att_rows, {"frame": "imu"}),
              reference_from_rows("autopilot_velocity", "GLOBAL_POSITION_INT", vel_rows),
              reference_from_rows("autopilot_position", "GLOBAL_POSITION_INT", pos_rows)):
        if s is not None:
            reference[s.name] = s
    meta = {"format": "tlog", "params": params, "vehicle": vehicle_from_mav_type(mav_type),
            "pending_bytes_at_end": codec.pending_bytes}
    return LogData(p, "tlog", "rx", samples, reference, counters, meta)
