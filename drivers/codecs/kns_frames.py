"""KNS serial frames (IMU increments, RVS height and Doppler velocity): encoder and decoder.

Byte layout: docs/protocols.md, section 1 (KNS serial frames). All fields little-endian.
"""

from __future__ import annotations

import re
import struct
import zlib
from enum import IntEnum, IntFlag

from drivers.codecs.framing import Deframer
from drivers.counters import Counters, Reason
from drivers.samples import DopplerVelocity, ImuSample, RadarAltitude, Sample, Vec3
from drivers.validation import Limits, admit

SYNC = b"\xa5\x5a"
_HEADER = struct.Struct("<2sBBHQ")  # sync, msg id, payload length, counter, t_device_us
_IMU = struct.Struct("<6fIH")  # dtheta xyz rad, dv xyz m/s, interval us, status
_RVS = struct.Struct("<3fBB")  # height m, vx m/s, vz m/s, flags, quality
_CRC = struct.Struct("<I")
HEADER_LEN = _HEADER.size  # 14
CRC_LEN = _CRC.size  # 4
_CRC_FROM = len(SYNC)  # the CRC-32 covers the frame from after the sync bytes to the CRC


class MsgId(IntEnum):
    """KNS frame message ids."""

    IMU = 0x01
    RVS = 0x02


PAYLOAD_LEN = {MsgId.IMU: _IMU.size, MsgId.RVS: _RVS.size}  # 30, 14


class ImuStatus(IntFlag):
    """KNS IMU status bits; any of IMU_FAULTS makes the sample invalid."""

    GYRO_FAULT = 0x01
    ACCEL_FAULT = 0x02
    OVERRANGE = 0x04
    TEMPERATURE_WARNING = 0x08


IMU_FAULTS = ImuStatus.GYRO_FAULT | ImuStatus.ACCEL_FAULT | ImuStatus.OVERRANGE


class RvsFlags(IntFlag):
    """KNS RVS validity flags."""

    HEIGHT_VALID = 0x01
    VELOCITY_VALID = 0x02
    FAULT = 0x04


def _frame(msg_id: MsgId, counter: int, t_device_us: int, payload: bytes) -> bytes:
    body = _HEADER.pack(SYNC, msg_id, len(payload), counter & 0xFFFF, t_device_us) + payload
    return body + _CRC.pack(zlib.crc32(body[_CRC_FROM:]))


def pack_imu_frame(
    *, counter: int, t_device_us: int, dtheta_b_rad: Vec3, dv_b_mps: Vec3, interval_us: int, status: int = 0
) -> bytes:
    """KNS IMU frame bytes (48) from increments (rad, m/s) over ``interval_us``."""
    return _frame(MsgId.IMU, counter, t_device_us, _IMU.pack(*dtheta_b_rad, *dv_b_mps, interval_us, status))


def pack_rvs_frame(
    *, counter: int, t_device_us: int, height_m: float, vx_a_mps: float, vz_a_mps: float, flags: int, quality: int = 255
) -> bytes:
    """KNS RVS frame bytes (32) from height (m) and antenna-axis velocity (m/s)."""
    return _frame(MsgId.RVS, counter, t_device_us, _RVS.pack(height_m, vx_a_mps, vz_a_mps, flags, quality))


class KnsEncoder:
    """Samples -> KNS frames, numbering each message id's frames 0, 1, 2, ..."""

    def __init__(self) -> None:
        self._counter = {MsgId.IMU: 0, MsgId.RVS: 0}

    def _next(self, msg_id: MsgId) -> int:
        c = self._counter[msg_id]
        self._counter[msg_id] = (c + 1) & 0xFFFF
        return c

    def encode_imu(self, s: ImuSample) -> bytes:
        """IMU frame from an increment sample (``dtheta_b_rad``, ``dv_b_mps``, ``dt_s``)."""
        return pack_imu_frame(
            counter=self._next(MsgId.IMU),
            t_device_us=round(s.t_device_s * 1e6),
            dtheta_b_rad=s.dtheta_b_rad,
            dv_b_mps=s.dv_b_mps,
            interval_us=round(s.dt_s * 1e6),
            status=s.status,
        )

    def encode_rvs(self, height: RadarAltitude, velocity: DopplerVelocity) -> bytes:
        """RVS frame from one height and one velocity sample of the same instant."""
        flags = (RvsFlags.HEIGHT_VALID if height.valid else 0) | (RvsFlags.VELOCITY_VALID if velocity.valid else 0)
        return pack_rvs_frame(
            counter=self._next(MsgId.RVS),
            t_device_us=round(height.t_device_s * 1e6),
            height_m=height.height_m,
            vx_a_mps=velocity.vx_a_mps,
            vz_a_mps=velocity.vz_a_mps,
            flags=flags,
            quality=velocity.quality,
        )


class _KnsDeframer(Deframer[bytearray]):
    start = re.compile(re.escape(SYNC[:1]))

    def _length(self, buf: bytearray, i: int) -> int:
        n = len(buf) - i
        if (n > 1 and buf[i + 1] != SYNC[1]) or (n > 2 and buf[i + 2] not in PAYLOAD_LEN):
            return -1
        if n < 4:
            return 0
        return HEADER_LEN + buf[i + 3] + CRC_LEN if PAYLOAD_LEN[buf[i + 2]] == buf[i + 3] else -1

    def _check(self, frame: bytearray) -> bytearray | Reason:
        ok = zlib.crc32(memoryview(frame)[_CRC_FROM:-CRC_LEN]) == _CRC.unpack_from(frame, len(frame) - CRC_LEN)[0]
        return frame if ok else Reason.CRC


class KnsFrameCodec:
    """KNS IMU and RVS frames -> ImuSample, RadarAltitude + DopplerVelocity.

    Sample sources are ``"<source>/KNS_IMU"`` and ``"<source>/KNS_RVS"``. Per message id,
    a counter step of n > 1 counts n - 1 ``lost_frames``; a repeated counter is a
    ``duplicate`` (frame dropped); a step with the device time going backwards is a
    ``counter_reset`` (device restart; frame kept).
    """

    def __init__(self, source: str, *, limits: Limits = Limits(), counters: Counters | None = None) -> None:
        self.source = source
        self.limits = limits
        self.counters = counters if counters is not None else Counters()
        self.frames_admitted = 0
        self._deframer = _KnsDeframer(source, self.counters)
        self._sources = {MsgId.IMU: f"{source}/KNS_IMU", MsgId.RVS: f"{source}/KNS_RVS"}
        self._last: dict[int, tuple[int, int]] = {}  # msg id -> (counter, t_device_us)

    @property
    def pending_bytes(self) -> int:
        """Bytes held while waiting for the rest of a frame."""
        return self._deframer.pending_bytes

    def _sequence_ok(self, msg_id: int, counter: int, t_us: int, src: str) -> bool:
        last = self._last.get(msg_id)
        if last is not None:
            step = (counter - last[0]) & 0xFFFF
            if step == 0:
                self.counters.reject(src, Reason.DUPLICATE)
                return False
            if t_us < last[1]:
                self.counters.reject(src, Reason.COUNTER_RESET)
            elif step > 1:
                self.counters.reject(src, Reason.LOST_FRAMES, step - 1)
        self._last[msg_id] = (counter, t_us)
        return True

    def feed(self, data: bytes, t_rx_s: float) -> list[Sample]:
        """Samples decoded from ``data`` received at ``t_rx_s`` (monotonic s)."""
        out: list[Sample] = []
        for frame in self._deframer.push(data):
            _, msg_id, _, counter, t_us = _HEADER.unpack_from(frame)
            src = self._sources[msg_id]
            if not self._sequence_ok(msg_id, counter, t_us, src):
                continue
            self.frames_admitted += 1
            t_dev = t_us / 1e6
            if msg_id == MsgId.IMU:
                dtx, dty, dtz, dvx, dvy, dvz, interval_us, status = _IMU.unpack_from(frame, HEADER_LEN)
                sample: Sample = ImuSample(
                    t_device_s=t_dev,
                    t_rx_s=t_rx_s,
                    source=src,
                    valid=not status & IMU_FAULTS,
                    dtheta_b_rad=(dtx, dty, dtz),
                    dv_b_mps=(dvx, dvy, dvz),
                    dt_s=interval_us / 1e6,
                    status=status,
                )
                admit(out, sample, self.limits, self.counters)
            else:
                h, vx, vz, flags, quality = _RVS.unpack_from(frame, HEADER_LEN)
                healthy = not flags & RvsFlags.FAULT
                height = RadarAltitude(
                    t_device_s=t_dev,
                    t_rx_s=t_rx_s,
                    source=src,
                    valid=healthy and bool(flags & RvsFlags.HEIGHT_VALID),
                    height_m=h,
                )
                velocity = DopplerVelocity(
                    t_device_s=t_dev,
                    t_rx_s=t_rx_s,
                    source=src,
                    valid=healthy and bool(flags & RvsFlags.VELOCITY_VALID),
                    vx_a_mps=vx,
                    vz_a_mps=vz,
                    quality=quality,
                )
                for sample in (height, velocity):
                    admit(out, sample, self.limits, self.counters)
        return out
