"""NMEA 0183 codec: GGA, RMC, VTG, GST (pynmeagps) assembled into one GnssFix per epoch."""

from __future__ import annotations

import datetime
import math
from dataclasses import dataclass

from pynmeagps import NMEAMessage, NMEAReader
from pynmeagps.exceptions import NMEAMessageError, NMEAParseError, NMEATypeError

from drivers.counters import Counters, Reason
from drivers.samples import GnssFix
from drivers.validation import Limits, admit

_KNOT_MPS = 1852.0 / 3600.0
_KMH_MPS = 1.0 / 3.6
_MAX_LINE = 512  # longer runs without a line end are taken as garbage
_FIX_NONE = 1  # MAVLink GPS_FIX_TYPE_NO_FIX
_FIX_2D = 2  # MAVLink GPS_FIX_TYPE_2D_FIX: the least fix that is valid and ready
# GGA quality -> MAVLink GPS_FIX_TYPE (a GGA with altitude is a 3D fix; 6 = dead reckoning)
_GGA_FIX_TYPE = {0: 1, 1: 3, 2: 4, 3: 3, 4: 6, 5: 5, 6: 1, 7: 1, 8: 1}
SENTENCES = frozenset({"GGA", "RMC", "VTG", "GST"})


@dataclass(frozen=True, slots=True)
class NmeaConfig:
    """Sentences making a complete epoch (the fix is emitted as soon as all arrived)."""

    expected_sentences: frozenset[str] = SENTENCES


def nmea_checksum_ok(sentence: bytes) -> bool:
    """Whether ``$...*hh`` carries the XOR checksum of the bytes between ``$`` and ``*``."""
    star = sentence.rfind(b"*")
    if star < 1 or len(sentence) - star != 3:
        return False
    x = 0
    for c in sentence[1:star]:
        x ^= c
    try:
        return int(sentence[star + 1 :], 16) == x
    except ValueError:
        return False


def _seconds_of_day(t: datetime.time) -> float:
    return t.hour * 3600.0 + t.minute * 60.0 + t.second + t.microsecond / 1e6


def _num(value) -> float | None:
    return None if value == "" or value is None else float(value)


def _velocity_ne(speed_mps: float | None, course_deg: float | None) -> tuple[float, float, None] | None:
    if speed_mps is None or (course_deg is None and speed_mps != 0.0):
        return None
    course = math.radians(course_deg or 0.0)
    return (speed_mps * math.cos(course), speed_mps * math.sin(course), None)


class NmeaCodec:
    """NMEA bytes -> one GnssFix per epoch (sentences with the same UTC time).

    An epoch is emitted when all expected sentences arrived, or when a sentence of a new
    epoch starts; VTG (no time field) joins the open epoch. A sentence is the text from
    the last ``$`` before a line end. Sample source ``"<source>/NMEA"``; ``t_device_s`` and
    ``t_valid_s`` are UTC seconds of day; ``t_rx_s`` is that of the epoch's last sentence.
    """

    def __init__(
        self,
        source: str,
        *,
        config: NmeaConfig = NmeaConfig(),
        limits: Limits = Limits(),
        counters: Counters | None = None,
    ) -> None:
        self.source = source
        self.config = config
        self.limits = limits
        self.counters = counters if counters is not None else Counters()
        self.frames_admitted = 0
        self._sample_source = f"{source}/NMEA"
        self._buf = bytearray()
        self._parts: dict[str, NMEAMessage] = {}
        self._epoch: datetime.time | None = None
        self._last_emitted: datetime.time | None = None
        self._t_rx_s = 0.0

    @property
    def pending_bytes(self) -> int:
        """Bytes held while waiting for a line end."""
        return len(self._buf)

    def feed(self, data: bytes, t_rx_s: float) -> list[GnssFix]:
        """Fixes completed by ``data`` received at ``t_rx_s`` (monotonic s)."""
        buf = self._buf
        buf += data
        out: list[GnssFix] = []
        garbage = pos = 0
        while (end := buf.find(b"\n", pos)) >= 0:
            start = buf.rfind(b"$", pos, end)
            if start < 0:
                garbage += end + 1 - pos
            else:
                garbage += start - pos
                if not self._sentence(bytes(buf[start:end]).rstrip(b"\r"), t_rx_s, out):
                    garbage += end + 1 - start
            pos = end + 1
        if len(buf) - pos > _MAX_LINE:
            start = buf.rfind(b"$", pos)
            cut = start if start >= 0 and len(buf) - start <= _MAX_LINE else len(buf)
            garbage += cut - pos
            pos = cut
        del buf[:pos]
        if garbage:
            self.counters.reject(self.source, Reason.GARBAGE_BYTES, garbage)
        return out

    def _sentence(self, sentence: bytes, t_rx_s: float, out: list[GnssFix]) -> bool:
        """Handle one sentence; False if it is rejected as garbage (bad checksum or unparsable)."""
        if not nmea_checksum_ok(sentence):
            self.counters.reject(self.source, Reason.CRC)
            return False
        self.frames_admitted += 1
        try:
            msg = NMEAReader.parse(sentence + b"\r\n")
        except (NMEAParseError, NMEAMessageError, NMEATypeError, ValueError):
            msg = None
        if msg is None:
            self.counters.reject(self.source, Reason.UNKNOWN_MESSAGE)
            return False
        kind = msg.msgID
        if kind not in SENTENCES:
            self.counters.reject(self.source, Reason.IGNORED)
            return True
        t = getattr(msg, "time", "") or None
        if t is not None and t == self._last_emitted and self._epoch is None:
            self.counters.reject(self.source, Reason.IGNORED)  # late part of an epoch already emitted
            return True
        if t is not None and self._epoch is not None and t != self._epoch:
            self._emit(out)
        if t is not None:
            self._epoch = t
        self._parts[kind] = msg
        self._t_rx_s = t_rx_s
        if self.config.expected_sentences <= self._parts.keys():
            self._emit(out)
        return True

    def _emit(self, out: list[GnssFix]) -> None:
        parts, epoch = self._parts, self._epoch
        self._parts, self._epoch, self._last_emitted = {}, None, epoch
        gga, rmc, vtg, gst = (parts.get(k) for k in ("GGA", "RMC", "VTG", "GST"))
        pos = gga or rmc
        if epoch is None or pos is None:
            self.counters.reject(self.source, Reason.IGNORED)  # epoch without time or position
            return
        if gga is not None:
            fix_type = _GGA_FIX_TYPE.get(gga.quality, _FIX_NONE) if gga.quality != "" else _FIX_NONE
        else:
            fix_type = _FIX_2D if rmc.status == "A" else _FIX_NONE
        lat, lon = _num(pos.lat), _num(pos.lon)
        if lat is None or lon is None:
            fix_type = min(fix_type, _FIX_NONE)
        sog_kmh = _num(vtg.sogk) if vtg is not None else None
        sog_kn = _num(vtg.sogn) if vtg is not None else None
        spd_kn = _num(rmc.spd) if rmc is not None else None
        if sog_kmh is not None:
            v_ned = _velocity_ne(sog_kmh * _KMH_MPS, _num(vtg.cogt))
        elif sog_kn is not None:
            v_ned = _velocity_ne(sog_kn * _KNOT_MPS, _num(vtg.cogt))
        elif spd_kn is not None:
            v_ned = _velocity_ne(spd_kn * _KNOT_MPS, _num(rmc.cog))
        else:
            v_ned = None
        h_msl = _num(gga.alt) if gga is not None else None
        sep = (_num(gga.sep) or 0.0) if gga is not None else 0.0
        sigma_h = sigma_v = None
        if gst is not None:
            s_lat, s_lon = _num(gst.stdLat), _num(gst.stdLong)
            if s_lat is not None and s_lon is not None:
                sigma_h = math.sqrt(0.5 * (s_lat * s_lat + s_lon * s_lon))
            sigma_v = _num(gst.stdAlt)
        valid = (
            fix_type >= _FIX_2D
            and (rmc is None or rmc.status == "A")
            and (vtg is None or getattr(vtg, "posMode", "A") != "N")
        )
        t_s = _seconds_of_day(epoch)
        fix = GnssFix(
            t_device_s=t_s,
            t_rx_s=self._t_rx_s,
            source=self._sample_source,
            valid=valid,
            lat_rad=math.radians(lat) if lat is not None else math.nan,
            lon_rad=math.radians(lon) if lon is not None else math.nan,
            h_m=None if h_msl is None else h_msl + sep,
            h_msl_m=h_msl,
            v_ned_mps=v_ned,
            sigma_h_m=sigma_h,
            sigma_v_m=sigma_v,
            fix_type=fix_type,
            num_sats=int(gga.numSV) if gga is not None and gga.numSV != "" else None,
            ready=fix_type >= _FIX_2D,
            t_valid_s=t_s,
        )
        admit(out, fix, self.limits, self.counters)


def encode_nmea(fix: GnssFix, *, talker: str = "GP", date: datetime.date = datetime.date(2024, 1, 1)) -> bytes:
    """GGA, RMC, VTG and GST sentences (bytes, CR LF ended) for ``fix``; time of day from ``t_valid_s``."""
    sod = fix.t_valid_s or 0.0
    t = (datetime.datetime.combine(date, datetime.time()) + datetime.timedelta(seconds=sod)).time()
    lat, lon = math.degrees(fix.lat_rad), math.degrees(fix.lon_rad)
    position = {"lat": lat, "NS": "N" if lat >= 0 else "S", "lon": lon, "EW": "E" if lon >= 0 else "W"}
    quality = {0: 0, 1: 0, 2: 1, 3: 1, 4: 2, 5: 5, 6: 4}.get(fix.fix_type, 1)
    h_msl = fix.h_msl_m if fix.h_msl_m is not None else fix.h_m or 0.0
    sep = (fix.h_m if fix.h_m is not None else h_msl) - h_msl
    vn, ve = (fix.v_ned_mps or (0.0, 0.0, None))[:2]
    speed_kn = round(math.hypot(vn, ve) / _KNOT_MPS, 3)
    speed_kmh = round(math.hypot(vn, ve) / _KMH_MPS, 3)
    course_deg = round(math.degrees(math.atan2(ve, vn)) % 360.0, 3)
    status, mode = ("A", "A") if fix.valid else ("V", "N")
    s_h, s_v = round(fix.sigma_h_m or 0.0, 3), round(fix.sigma_v_m or 0.0, 3)
    sentences = (
        NMEAMessage(
            talker, "GGA", 0, time=t, **position, quality=quality, numSV=fix.num_sats or 0, HDOP=1.0,
            alt=round(h_msl, 3), altUnit="M", sep=round(sep, 3), sepUnit="M",
        ),
        NMEAMessage(
            talker, "RMC", 0, time=t, status=status, **position, spd=speed_kn, cog=course_deg, date=date, posMode=mode
        ),
        NMEAMessage(
            talker, "VTG", 0, cogt=course_deg, cogtUnit="T", cogmUnit="M", sogn=speed_kn, sognUnit="N",
            sogk=speed_kmh, sogkUnit="K", posMode=mode,
        ),
        NMEAMessage(
            talker, "GST", 0, time=t, rangeRms=s_h, stdMajor=s_h, stdMinor=s_h, orient=0.0, stdLat=s_h, stdLong=s_h,
            stdAlt=s_v,
        ),
    )
    return b"".join(s.serialize() for s in sentences)
