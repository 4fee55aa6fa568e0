"""MAVLink 1/2 codec (pymavlink, ardupilotmega dialect): SPEC section 4.1 messages <-> samples.

Framing and resynchronisation are ours (``drivers.codecs.framing``); pymavlink's
``MAVLink.decode`` checks the CRC (with CRC extra) and unpacks. MAVLink 2 signatures are
verified here, not by pymavlink: its check records a stream's replay timestamp before it
has verified the signature, so one forged frame could lock out the genuine stream. The
13-byte signature block lies outside the CRC: with a key the deframer checks it; without
one it is an unchecked tail that cannot swallow the next frame.
"""

from __future__ import annotations

import hashlib
import math
import re
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.codecs.framing import Deframer
from drivers.counters import Counters, Reason
from drivers.samples import (AttitudeReference, BaroPressure, DopplerVelocity, GnssFix, ImuSample, RadarAltitude, Sample,
                             TimeSync, Vec3)
from drivers.validation import G0_MPS2, Limits, admit

_STX_V1 = 0xFE
_STX_V2 = 0xFD
_IFLAG_SIGNED = 0x01
_SIGNATURE_LEN = 13  # link id (1), timestamp (6, 10 us units), signature (6)
_SIGNATURE_HASH_LEN = 6  # the signature: first 48 bits of SHA-256(key + frame up to it)
_V1_OVERHEAD = 8  # MAVLink 1 header (6) + CRC (2), bytes
_V2_OVERHEAD = 12  # MAVLink 2 header (10) + CRC (2), bytes, without the signature
_MG_TO_MPS2 = G0_MPS2 * 1e-3
_HIGHRES_IMU_ACC_GYRO = 0x3F  # fields_updated bits of x/y/z acc and gyro
_HIGHRES_IMU_ABS_PRESSURE = 0x200        # HIGHRES_IMU fields_updated bits
_HIGHRES_IMU_TEMPERATURE = 0x1000
HIGHRES_BARO_INTERVAL_S = 0.1            # a barometer from HIGHRES_IMU at most at 10 Hz
_U16_UNKNOWN = 0xFFFF
_U8_UNKNOWN = 0xFF


@dataclass(frozen=True, slots=True)
class RawImuScale:
    """RAW_IMU counts to SI: m/s^2 and rad/s per LSB (default: ArduPilot's mG and mrad/s)."""

    accel_mps2_per_lsb: float = _MG_TO_MPS2
    gyro_radps_per_lsb: float = 1e-3


@dataclass(frozen=True, slots=True)
class MavlinkConfig:
    """Link options: accepted senders, signing, RAW_IMU scale, geoid undulation (m) for MSL heights.

    ``allowed_systems``/``allowed_components``: None accepts any id. With a
    ``signing_key`` (32 bytes) signed frames are verified; ``require_signing`` also
    rejects unsigned ones.
    """

    allowed_systems: frozenset[int] | None = None
    allowed_components: frozenset[int] | None = None
    signing_key: bytes | None = None
    require_signing: bool = False
    raw_imu_scale: RawImuScale = RawImuScale()
    datagrams: bool = False                  # each feed() is one whole datagram (UDP)
    geoid_undulation_m: float = 0.0


def frame_length(buf: bytes | bytearray, i: int) -> int:
    """Total length (bytes) of the MAVLink 1/2 frame whose start byte is ``buf[i]`` (0xFE or
    0xFD), from its header: 0 while the header is incomplete, -1 for impossible
    incompatibility flags (MAVLink 2)."""
    n = len(buf) - i
    if buf[i] == _STX_V1:
        return buf[i + 1] + _V1_OVERHEAD if n > 1 else 0
    if n < 3:
        return 0
    flags = buf[i + 2]
    if flags & ~_IFLAG_SIGNED:
        return -1
    return buf[i + 1] + _V2_OVERHEAD + (_SIGNATURE_LEN if flags else 0)


class _MavlinkDeframer(Deframer[mavlink.MAVLink_message]):
    start = re.compile(b"[\xfd\xfe]")

    def __init__(self, source: str, counters: Counters, mav: mavlink.MAVLink, key: bytes | None,
                 datagrams: bool = False) -> None:
        super().__init__(source, counters, datagrams)
        self._mav = mav
        self._key = key

    _length = staticmethod(frame_length)

    def _check(self, frame: bytearray) -> mavlink.MAVLink_message | Reason:
        try:
            msg = self._mav.decode(frame)
        except mavlink.MAVError:
            return Reason.CRC
        if isinstance(msg, mavlink.MAVLink_unknown):
            return Reason.UNKNOWN_MESSAGE
        if self._key is not None and _signed(frame):
            digest = hashlib.sha256(self._key + frame[:-_SIGNATURE_HASH_LEN]).digest()[:_SIGNATURE_HASH_LEN]
            if digest != frame[-_SIGNATURE_HASH_LEN:]:
                return Reason.BAD_SIGNATURE
        return msg

    def _tail(self, msg: mavlink.MAVLink_message) -> int:
        return _SIGNATURE_LEN if self._key is None and _signed(msg.get_msgbuf()) else 0


def _signed(frame: bytearray) -> bool:
    return frame[0] == _STX_V2 and bool(frame[2] & _IFLAG_SIGNED)


_LATE_FRAMES = 16      # a frame at most this far behind its sender's newest is late, not a jump
_IMU_MESSAGES = frozenset({"HIGHRES_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "RAW_IMU"})


def _vec(x: float, y: float, z: float, scale: float = 1.0) -> Vec3:
    return (x * scale, y * scale, z * scale)


class MavlinkCodec:
    """MAVLink bytes -> samples (SPEC 4.1): IMU, GNSS, radar altitude, Doppler velocity, TIMESYNC.

    Framing-level counts go to ``source``; sample-level ones to the sample's source
    ``"<source>/<MESSAGE>[:<instance id>]"``. Sequence gaps per (system, component)
    count ``lost_frames`` on ``source``. ``observer(msg, t_rx_s)``, when given, sees every
    admitted message (samples or not: HEARTBEAT, COMMAND_ACK, ...) before it is decoded.
    ``frames_admitted`` counts the admitted frames of the link's own systems: the allowed
    ones, or without that list the first system admitted (what a link answers).
    """

    def __init__(
        self,
        source: str,
        *,
        config: MavlinkConfig = MavlinkConfig(),
        limits: Limits = Limits(),
        counters: Counters | None = None,
        observer: Callable[[mavlink.MAVLink_message, float], None] | None = None,
    ) -> None:
        if config.require_signing and config.signing_key is None:
            raise ValueError("require_signing needs a signing_key")
        self.source = source
        self.config = config
        self.limits = limits
        self.counters = counters if counters is not None else Counters()
        self.observer = observer
        self._baro_t: dict[str, float] = {}   # source -> device time of its last barometer
        self._deframer = _MavlinkDeframer(source, self.counters, mavlink.MAVLink(None), config.signing_key,
                                          config.datagrams)
        self._seq: dict[tuple[int, int], int] = {}
        self._last_frame: dict[tuple[int, int], bytes] = {}
        self._signature_ts: dict[tuple[int, int, int], int] = {}
        self._last_t_device_s: dict[str, float] = {}
        self._last_fix_t_s: dict[str, float] = {}
        self.frames_admitted = 0
        self._own_system: int | None = None
        self._handlers: dict[str, Callable[[mavlink.MAVLink_message, float, list[Sample]], None]] = {
            "HIGHRES_IMU": self._highres_imu,
            "SCALED_IMU": self._scaled_imu,
            "SCALED_IMU2": self._scaled_imu,
            "SCALED_IMU3": self._scaled_imu,
            "RAW_IMU": self._raw_imu,
            "GPS_INPUT": self._gps_input,
            "GPS_RAW_INT": self._gps_raw,
            "GPS2_RAW": self._gps_raw,
            "DISTANCE_SENSOR": self._distance_sensor,
            "OPTICAL_FLOW": self._optical_flow,
            "TIMESYNC": self._timesync,
            "ATTITUDE": self._attitude,
            "SCALED_PRESSURE": self._scaled_pressure,
            "SCALED_PRESSURE2": self._scaled_pressure,
        }

    @property
    def pending_bytes(self) -> int:
        """Bytes held while waiting for the rest of a frame."""
        return self._deframer.pending_bytes

    def feed(self, data: bytes, t_rx_s: float) -> list[Sample]:
        """Samples decoded from ``data`` received at ``t_rx_s`` (monotonic s)."""
        out: list[Sample] = []
        observer = self.observer
        for msg in self._deframer.push(data):
            if self._admissible(msg):
                if observer is not None:
                    observer(msg, t_rx_s)
                handler = self._handlers.get(msg.get_type())
                if handler is None:
                    self.counters.reject(self.source, Reason.IGNORED)
                else:
                    handler(msg, t_rx_s, out)
        return out

    def _admissible(self, msg: mavlink.MAVLink_message) -> bool:
        cfg = self.config
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if cfg.signing_key is not None:
            frame = msg.get_msgbuf()
            if _signed(frame):
                if not self._fresh_signature(frame, sysid, compid):
                    self.counters.reject(self.source, Reason.BAD_SIGNATURE)
                    return False
            elif cfg.require_signing:
                self.counters.reject(self.source, Reason.UNSIGNED)
                return False
        if (cfg.allowed_systems is not None and sysid not in cfg.allowed_systems) or (
            cfg.allowed_components is not None and compid not in cfg.allowed_components
        ):
            self.counters.reject(self.source, Reason.BAD_SOURCE)
            return False
        seq = msg.get_seq()
        last = self._seq.get((sysid, compid))
        step = 1 if last is None else (seq - last) & 0xFF
        frame = bytes(msg.get_msgbuf())
        if step == 0 and frame == self._last_frame.get((sysid, compid)):
            # the same frame again (a duplicated datagram); a sender that does not count
            # its frames repeats the number, not the bytes
            self.counters.reject(self.source, Reason.DUPLICATE)
            return False
        self._last_frame[(sysid, compid)] = frame
        if step > 0x100 - _LATE_FRAMES:    # just behind the newest: a late (reordered) frame
            self.counters.reject(self.source, Reason.REORDERED)
            # kept, the reorder window puts it in place -- except an IMU rate sample: its
            # interval is taken from the previous sample, so the one after it covers it
            return msg.get_type() not in _IMU_MESSAGES
        self._seq[(sysid, compid)] = seq
        if step > 1:
            self.counters.reject(self.source, Reason.LOST_FRAMES, step - 1)
        if self._own_system is None:
            self._own_system = sysid
        if cfg.allowed_systems is not None or sysid == self._own_system:
            self.frames_admitted += 1
        return True

    def _fresh_signature(self, frame: bytearray, sysid: int, compid: int) -> bool:
        """Whether the (already verified) signature timestamp advances its stream: no replay."""
        stream = (frame[-_SIGNATURE_LEN], sysid, compid)  # link id
        timestamp = int.from_bytes(frame[-_SIGNATURE_LEN + 1 : -_SIGNATURE_HASH_LEN], "little")
        if timestamp <= self._signature_ts.get(stream, -1):
            return False
        self._signature_ts[stream] = timestamp
        return True

    def _imu(self, out: list[Sample], src: str, t_dev: float, t_rx: float, omega: Vec3, f: Vec3, valid: bool) -> None:
        last = self._last_t_device_s.get(src)
        self._last_t_device_s[src] = t_dev
        dt = t_dev - last if last is not None and t_dev > last else None
        sample = ImuSample(
            t_device_s=t_dev, t_rx_s=t_rx, source=src, valid=valid, omega_b_radps=omega, f_b_mps2=f, dt_s=dt
        )
        admit(out, sample, self.limits, self.counters)

    def _highres_imu(self, m, t_rx: float, out: list[Sample]) -> None:
        self._imu(
            out,
            f"{self.source}/HIGHRES_IMU:{m.id}",
            m.time_usec / 1e6,
            t_rx,
            _vec(m.xgyro, m.ygyro, m.zgyro),
            _vec(m.xacc, m.yacc, m.zacc),
            m.fields_updated & _HIGHRES_IMU_ACC_GYRO == _HIGHRES_IMU_ACC_GYRO,
        )
        # its abs_pressure (ArduPilot fills it from its first barometer): a barometer with no
        # stream of its own, at most every HIGHRES_BARO_INTERVAL_S of device time
        if m.fields_updated & _HIGHRES_IMU_ABS_PRESSURE:
            src, t_dev = f"{self.source}/HIGHRES_IMU:{m.id}/baro", m.time_usec / 1e6
            last = self._baro_t.get(src)
            if last is None or not 0.0 <= t_dev - last < HIGHRES_BARO_INTERVAL_S - 1e-6:
                self._baro_t[src] = t_dev
                baro = BaroPressure(t_device_s=t_dev, t_rx_s=t_rx, source=src,
                                    pressure_pa=m.abs_pressure * 100.0,
                                    temperature_c=m.temperature
                                    if m.fields_updated & _HIGHRES_IMU_TEMPERATURE else None)
                admit(out, baro, self.limits, self.counters)

    def _scaled_imu(self, m, t_rx: float, out: list[Sample]) -> None:
        self._imu(
            out,
            f"{self.source}/{m.get_type()}",
            m.time_boot_ms / 1e3,
            t_rx,
            _vec(m.xgyro, m.ygyro, m.zgyro, 1e-3),
            _vec(m.xacc, m.yacc, m.zacc, _MG_TO_MPS2),
            True,
        )

    def _raw_imu(self, m, t_rx: float, out: list[Sample]) -> None:
        scale = self.config.raw_imu_scale
        self._imu(
            out,
            f"{self.source}/RAW_IMU:{m.id}",
            m.time_usec / 1e6,
            t_rx,
            _vec(m.xgyro, m.ygyro, m.zgyro, scale.gyro_radps_per_lsb),
            _vec(m.xacc, m.yacc, m.zacc, scale.accel_mps2_per_lsb),
            True,
        )

    def _repeated_fix(self, src: str, t_dev_s: float, fix_type: int) -> bool:
        """Whether a fix of ``src`` carries the time stamp of its previous one: the autopilot
        sent the same fix again (ArduPilot does when its stream phase slips), counted as a
        duplicate -- not a frozen receiver. Epochs without a fix (often stamped 0) are left
        to the fix-type check."""
        if fix_type < mavlink.GPS_FIX_TYPE_2D_FIX or t_dev_s <= 0.0:
            return False
        if self._last_fix_t_s.get(src) == t_dev_s:
            self.counters.reject(src, Reason.DUPLICATE,
                                 expected="the autopilot sent its last fix again (its stream phase slipped)")
            return True
        self._last_fix_t_s[src] = t_dev_s
        return False

    def _gps_input(self, m, t_rx: float, out: list[Sample]) -> None:
        if self._repeated_fix(f"{self.source}/GPS_INPUT:{m.gps_id}", m.time_usec / 1e6, m.fix_type):
            return
        ignore = m.ignore_flags
        h_msl = None if ignore & mavlink.GPS_INPUT_IGNORE_FLAG_ALT else m.alt
        if ignore & mavlink.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ:
            v_ned = None
        else:
            v_ned = (m.vn, m.ve, None if ignore & mavlink.GPS_INPUT_IGNORE_FLAG_VEL_VERT else m.vd)
        fix = GnssFix(
            t_device_s=m.time_usec / 1e6,
            t_rx_s=t_rx,
            source=f"{self.source}/GPS_INPUT:{m.gps_id}",
            valid=m.fix_type >= mavlink.GPS_FIX_TYPE_3D_FIX,
            lat_rad=math.radians(m.lat * 1e-7),
            lon_rad=math.radians(m.lon * 1e-7),
            h_m=None if h_msl is None else h_msl + self.config.geoid_undulation_m,
            h_msl_m=h_msl,
            v_ned_mps=v_ned,
            sigma_h_m=None if ignore & mavlink.GPS_INPUT_IGNORE_FLAG_HORIZONTAL_ACCURACY else m.horiz_accuracy,
            sigma_v_m=None if ignore & mavlink.GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY else m.vert_accuracy,
            sigma_vel_mps=None if ignore & mavlink.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY else m.speed_accuracy,
            fix_type=m.fix_type,
            num_sats=None if m.satellites_visible == _U8_UNKNOWN else m.satellites_visible,
            ready=m.fix_type >= mavlink.GPS_FIX_TYPE_2D_FIX,
            t_valid_s=m.time_week_ms / 1e3,
        )
        admit(out, fix, self.limits, self.counters)

    def _gps_raw(self, m, t_rx: float, out: list[Sample]) -> None:
        h_msl = m.alt / 1e3
        if m.vel == _U16_UNKNOWN or (m.cog == _U16_UNKNOWN and m.vel != 0):
            v_ned = None
        else:
            speed, course = m.vel / 100.0, math.radians(0.0 if m.cog == _U16_UNKNOWN else m.cog / 100.0)
            v_ned = (speed * math.cos(course), speed * math.sin(course), None)
        t_dev = m.time_usec / 1e6
        if self._repeated_fix(f"{self.source}/{m.get_type()}", t_dev, m.fix_type):
            return
        fix = GnssFix(
            t_device_s=t_dev,
            t_rx_s=t_rx,
            source=f"{self.source}/{m.get_type()}",
            valid=m.fix_type >= mavlink.GPS_FIX_TYPE_3D_FIX,
            lat_rad=math.radians(m.lat * 1e-7),
            lon_rad=math.radians(m.lon * 1e-7),
            h_m=m.alt_ellipsoid / 1e3 if m.alt_ellipsoid else h_msl + self.config.geoid_undulation_m,
            h_msl_m=h_msl,
            v_ned_mps=v_ned,
            sigma_h_m=m.h_acc / 1e3 if m.h_acc else None,
            sigma_v_m=m.v_acc / 1e3 if m.v_acc else None,
            sigma_vel_mps=m.vel_acc / 1e3 if m.vel_acc else None,
            fix_type=m.fix_type,
            num_sats=None if m.satellites_visible == _U8_UNKNOWN else m.satellites_visible,
            ready=m.fix_type >= mavlink.GPS_FIX_TYPE_2D_FIX,
            t_valid_s=t_dev,
        )
        admit(out, fix, self.limits, self.counters)

    def _attitude(self, m, t_rx: float, out: list[Sample]) -> None:
        att = AttitudeReference(t_device_s=m.time_boot_ms / 1e3, t_rx_s=t_rx,
                                source=f"{self.source}/ATTITUDE", roll_rad=m.roll,
                                pitch_rad=m.pitch, yaw_rad=m.yaw)
        admit(out, att, self.limits, self.counters)

    def _scaled_pressure(self, m, t_rx: float, out: list[Sample]) -> None:
        baro = BaroPressure(t_device_s=m.time_boot_ms / 1e3, t_rx_s=t_rx,
                            source=f"{self.source}/{m.get_type()}", pressure_pa=m.press_abs * 100.0,
                            temperature_c=m.temperature / 100.0)
        admit(out, baro, self.limits, self.counters)

    def _distance_sensor(self, m, t_rx: float, out: list[Sample]) -> None:
        src = f"{self.source}/DISTANCE_SENSOR:{m.id}"
        if m.orientation != mavlink.MAV_SENSOR_ROTATION_PITCH_270:
            self.counters.reject(src, Reason.WRONG_ORIENTATION)
            return
        valid = m.min_distance <= m.current_distance <= m.max_distance and m.signal_quality != 1
        sample = RadarAltitude(
            t_device_s=m.time_boot_ms / 1e3, t_rx_s=t_rx, source=src, valid=valid, height_m=m.current_distance / 100.0
        )
        admit(out, sample, self.limits, self.counters)

    def _optical_flow(self, m, t_rx: float, out: list[Sample]) -> None:
        src = f"{self.source}/OPTICAL_FLOW:{m.sensor_id}"
        t_dev = m.time_usec / 1e6
        velocity = DopplerVelocity(
            t_device_s=t_dev,
            t_rx_s=t_rx,
            source=src,
            valid=m.quality > 0,
            vx_a_mps=m.flow_comp_m_x,
            vz_a_mps=m.flow_comp_m_y,
            quality=m.quality,
        )
        admit(out, velocity, self.limits, self.counters)
        if m.ground_distance >= 0.0:
            height = RadarAltitude(t_device_s=t_dev, t_rx_s=t_rx, source=src, height_m=m.ground_distance)
            admit(out, height, self.limits, self.counters)

    def _timesync(self, m, t_rx: float, out: list[Sample]) -> None:
        sample = TimeSync(
            t_device_s=(m.tc1 or m.ts1) / 1e9, t_rx_s=t_rx, source=f"{self.source}/TIMESYNC", tc1_ns=m.tc1, ts1_ns=m.ts1
        )
        admit(out, sample, self.limits, self.counters)


class MavlinkEncoder:
    """Samples -> MAVLink frames from one system/component, for the emulator and tests.

    ImuSample -> HIGHRES_IMU (increments become mean rates), GnssFix -> GPS_INPUT,
    RadarAltitude -> DISTANCE_SENSOR (PITCH_270, cm, so at most 655.34 m),
    DopplerVelocity -> OPTICAL_FLOW, TimeSync -> TIMESYNC. MAVLink 2 unless ``mavlink1``;
    signed when a ``signing_key`` is given (MAVLink 2 only).
    """

    def __init__(
        self,
        system_id: int = 1,
        component_id: int = 1,
        *,
        mavlink1: bool = False,
        signing_key: bytes | None = None,
        link_id: int = 0,
        geoid_undulation_m: float = 0.0,
    ) -> None:
        if mavlink1 and signing_key is not None:
            raise ValueError("MAVLink 1 frames cannot be signed")
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.link_id = link_id
            self.mav.signing.sign_outgoing = True
        self._mavlink1 = mavlink1
        self._geoid_undulation_m = geoid_undulation_m

    def pack(self, msg: mavlink.MAVLink_message) -> bytes:
        """Frame bytes of ``msg``, advancing the sequence number."""
        data = msg.pack(self.mav, force_mavlink1=self._mavlink1)
        self.mav.seq = (self.mav.seq + 1) % 256
        return data

    def encode(self, s: Sample) -> bytes:
        """Frame bytes for one sample."""
        mav = self.mav
        if isinstance(s, ImuSample):
            if s.omega_b_radps is not None and s.f_b_mps2 is not None:
                w, f = s.omega_b_radps, s.f_b_mps2
            else:
                w, f = _vec(*s.dtheta_b_rad, 1.0 / s.dt_s), _vec(*s.dv_b_mps, 1.0 / s.dt_s)
            updated = _HIGHRES_IMU_ACC_GYRO if s.valid else 0
            msg = mav.highres_imu_encode(round(s.t_device_s * 1e6), *f, *w, 0, 0, 0, 0, 0, 0, 0, updated)
        elif isinstance(s, GnssFix):
            msg = self._gps_input(s)
        elif isinstance(s, RadarAltitude):
            cm = min(max(round(s.height_m * 100.0), 0), _U16_UNKNOWN - 1)
            msg = mav.distance_sensor_encode(
                round(s.t_device_s * 1e3),
                0,
                _U16_UNKNOWN - 1,
                cm,
                mavlink.MAV_DISTANCE_SENSOR_RADAR,
                0,
                mavlink.MAV_SENSOR_ROTATION_PITCH_270,
                _U8_UNKNOWN,
                signal_quality=100 if s.valid else 1,
            )
        elif isinstance(s, DopplerVelocity):
            quality = s.quality if s.valid else 0
            msg = mav.optical_flow_encode(round(s.t_device_s * 1e6), 0, 0, 0, s.vx_a_mps, s.vz_a_mps, quality, -1.0)
        else:
            msg = mav.timesync_encode(s.tc1_ns, s.ts1_ns)
        return self.pack(msg)

    def _gps_input(self, s: GnssFix) -> mavlink.MAVLink_message:
        ignore = 0
        h_msl = s.h_msl_m
        if h_msl is None and s.h_m is not None:
            h_msl = s.h_m - self._geoid_undulation_m
        v = s.v_ned_mps or (0.0, 0.0, None)
        for value, flag in (
            (h_msl, mavlink.GPS_INPUT_IGNORE_FLAG_ALT),
            (s.v_ned_mps, mavlink.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ),
            (v[2], mavlink.GPS_INPUT_IGNORE_FLAG_VEL_VERT),
            (s.sigma_vel_mps, mavlink.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY),
            (s.sigma_h_m, mavlink.GPS_INPUT_IGNORE_FLAG_HORIZONTAL_ACCURACY),
            (s.sigma_v_m, mavlink.GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY),
        ):
            if value is None:
                ignore |= flag
        ignore |= mavlink.GPS_INPUT_IGNORE_FLAG_HDOP | mavlink.GPS_INPUT_IGNORE_FLAG_VDOP
        return self.mav.gps_input_encode(
            round(s.t_device_s * 1e6),
            0,
            ignore,
            round((s.t_valid_s or 0.0) * 1e3),
            0,
            s.fix_type,
            round(math.degrees(s.lat_rad) * 1e7),
            round(math.degrees(s.lon_rad) * 1e7),
            h_msl or 0.0,
            0.0,
            0.0,
            v[0],
            v[1],
            v[2] or 0.0,
            s.sigma_vel_mps or 0.0,
            s.sigma_h_m or 0.0,
            s.sigma_v_m or 0.0,
            s.num_sats if s.num_sats is not None else _U8_UNKNOWN,
        )
