"""u-blox UBX codec: NAV-PVT -> GnssFix, with the receiver's latest spoofing (NAV-STATUS
spoofDetState) and jamming (MON-RF jammingState) indications (pyubx2 unpacks; framing and
checksum are ours)."""

from __future__ import annotations

import itertools
import math
import re

from pyubx2 import UBXMessage, UBXReader
from pyubx2.exceptions import UBXMessageError, UBXParseError, UBXTypeError

from drivers.codecs.framing import Deframer
from drivers.counters import Counters, Reason
from drivers.samples import GnssFix
from drivers.validation import Limits, admit

_SYNC = b"\xb5\x62"
_NAV_PVT = (0x01, 0x07)
_NAV_STATUS = (0x01, 0x03)
_MON_RF = (0x0A, 0x38)
_NAV_PVT_LEN = 92  # payload bytes
_HEADER_LEN = 6  # sync (2), class, id, payload length (2, little-endian)
_CK_LEN = 2  # CK_A, CK_B
_MAX_PAYLOAD = 4096  # larger lengths are taken as garbage
# UBX fixType -> MAVLink GPS_FIX_TYPE: no fix, dead reckoning only, 2D, 3D, GNSS + DR, time only
_FIX_TYPE = {0: 1, 1: 1, 2: 2, 3: 3, 4: 3, 5: 1}


def ubx_checksum(body: bytes | bytearray | memoryview) -> bytes:
    """8-bit Fletcher checksum (CK_A, CK_B) over class, id, length and payload.

    CK_A is the byte sum, CK_B the sum of the running CK_A values, both modulo 256.
    """
    running = list(itertools.accumulate(body))
    return bytes((running[-1] & 0xFF, sum(running) & 0xFF)) if running else b"\0\0"


class _UbxDeframer(Deframer[bytearray]):
    start = re.compile(re.escape(_SYNC[:1]))

    def _length(self, buf: bytearray, i: int) -> int:
        n = len(buf) - i
        if n > 1 and buf[i + 1] != _SYNC[1]:
            return -1
        if n < _HEADER_LEN:
            return 0
        length = buf[i + 4] | buf[i + 5] << 8
        return _HEADER_LEN + length + _CK_LEN if length <= _MAX_PAYLOAD else -1

    def _check(self, frame: bytearray) -> bytearray | Reason:
        return frame if ubx_checksum(memoryview(frame)[len(_SYNC) : -_CK_LEN]) == frame[-_CK_LEN:] else Reason.CRC


def _fix_type(m: UBXMessage) -> int:
    """MAVLink GPS_FIX_TYPE of a NAV-PVT: a 3D fix (3) with carrier solution float/fixed is
    RTK float (5) / RTK fixed (6), with differential corrections DGPS (4)."""
    fix = _FIX_TYPE.get(m.fixType, 1)
    if fix != 3:
        return fix
    return {1: 5, 2: 6}.get(m.carrSoln, 4 if m.diffSoln else 3)


class UbxCodec:
    """UBX bytes -> GnssFix from NAV-PVT; other UBX messages are counted ``ignored``.

    Sample source ``"<source>/NAV-PVT"``; ``t_device_s`` and ``t_valid_s`` are GPS time
    of week (iTOW), s.
    """

    def __init__(self, source: str, *, limits: Limits = Limits(), counters: Counters | None = None) -> None:
        self.source = source
        self.limits = limits
        self.counters = counters if counters is not None else Counters()
        self.frames_admitted = 0
        self._deframer = _UbxDeframer(source, self.counters)
        self._sample_source = f"{source}/NAV-PVT"
        self.spoofing_state: int | None = None      # latest NAV-STATUS spoofDetState
        self.jamming_state: int | None = None       # latest MON-RF jammingState (worst block)

    @property
    def pending_bytes(self) -> int:
        """Bytes held while waiting for the rest of a frame."""
        return self._deframer.pending_bytes

    def feed(self, data: bytes, t_rx_s: float) -> list[GnssFix]:
        """Fixes decoded from ``data`` received at ``t_rx_s`` (monotonic s)."""
        out: list[GnssFix] = []
        for frame in self._deframer.push(data):
            self.frames_admitted += 1
            kind = (frame[2], frame[3])
            if kind in (_NAV_STATUS, _MON_RF):
                self._status(frame, kind)
                continue
            if kind != _NAV_PVT:
                self.counters.reject(self.source, Reason.IGNORED)
                continue
            try:
                if len(frame) != _HEADER_LEN + _NAV_PVT_LEN + _CK_LEN:
                    raise UBXParseError("NAV-PVT length")
                m = UBXReader.parse(bytes(frame))
            except (UBXParseError, UBXMessageError, UBXTypeError):
                self.counters.reject(self.source, Reason.UNKNOWN_MESSAGE)
                continue
            fix_type = _fix_type(m)
            t_s = m.iTOW / 1e3
            fix = GnssFix(
                t_device_s=t_s,
                t_rx_s=t_rx_s,
                source=self._sample_source,
                valid=bool(m.gnssFixOk) and not getattr(m, "invalidLlh", 0),
                lat_rad=math.radians(m.lat),
                lon_rad=math.radians(m.lon),
                h_m=m.height / 1e3,
                h_msl_m=m.hMSL / 1e3,
                v_ned_mps=(m.velN / 1e3, m.velE / 1e3, m.velD / 1e3),
                sigma_h_m=m.hAcc / 1e3,
                sigma_v_m=m.vAcc / 1e3,
                sigma_vel_mps=m.sAcc / 1e3,
                fix_type=fix_type,
                num_sats=m.numSV,
                ready=bool(m.validTime) and fix_type >= 2,
                t_valid_s=t_s,
                spoofing_state=self.spoofing_state,
                jamming_state=self.jamming_state,
            )
            admit(out, fix, self.limits, self.counters)
        return out

    def _status(self, frame: bytearray, kind) -> None:
        """Keep the spoofing / jamming indication of a NAV-STATUS / MON-RF frame."""
        try:
            m = UBXReader.parse(bytes(frame))
        except (UBXParseError, UBXMessageError, UBXTypeError):
            self.counters.reject(self.source, Reason.UNKNOWN_MESSAGE)
            return
        if kind == _NAV_STATUS:
            self.spoofing_state = int(m.spoofDetState)
        else:
            states = [int(getattr(m, f"jammingState_{i + 1:02d}", 0)) for i in range(m.nBlocks)]
            self.jamming_state = max(states, default=0)


def encode_nav_pvt(fix: GnssFix, *, year: int = 2024, month: int = 1, day: int = 1) -> bytes:
    """NAV-PVT frame bytes for ``fix`` (iTOW from ``t_valid_s``; the date is a placeholder)."""
    itow_ms = round((fix.t_valid_s or 0.0) * 1e3)
    sod = (itow_ms // 1000) % 86400
    v = fix.v_ned_mps or (0.0, 0.0, 0.0)
    msg = UBXMessage(
        "NAV",
        "NAV-PVT",
        0,
        iTOW=itow_ms,
        year=year,
        month=month,
        day=day,
        hour=sod // 3600,
        min=sod // 60 % 60,
        second=sod % 60,
        validDate=int(fix.ready),
        validTime=int(fix.ready),
        fullyResolved=int(fix.ready),
        fixType={4: 3, 5: 3, 6: 3}.get(fix.fix_type, fix.fix_type if fix.fix_type >= 2 else 0),
        gnssFixOk=int(fix.valid),
        diffSoln=int(fix.fix_type == 4),
        carrSoln={5: 1, 6: 2}.get(fix.fix_type, 0),
        numSV=fix.num_sats or 0,
        lon=math.degrees(fix.lon_rad),
        lat=math.degrees(fix.lat_rad),
        height=round((fix.h_m or 0.0) * 1e3),
        hMSL=round((fix.h_msl_m if fix.h_msl_m is not None else fix.h_m or 0.0) * 1e3),
        hAcc=round((fix.sigma_h_m or 0.0) * 1e3),
        vAcc=round((fix.sigma_v_m or 0.0) * 1e3),
        velN=round(v[0] * 1e3),
        velE=round(v[1] * 1e3),
        velD=round((v[2] or 0.0) * 1e3),
        gSpeed=round(math.hypot(v[0], v[1]) * 1e3),
        sAcc=round((fix.sigma_vel_mps or 0.0) * 1e3),
    )
    return msg.serialize()
