"""Property-based fuzzing of every decoder: random bytes, cut and corrupted frames, garbage, random chunking.

Invariants: no exception escapes; every valid frame is recovered, in order, with the
samples a clean stream gives; every byte fed is either in a valid frame, counted as
``garbage_bytes``, or still pending; no counter gap is invented.
"""

from __future__ import annotations

import dataclasses
import functools
import struct
from collections.abc import Callable
from dataclasses import dataclass

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from pymavlink.generator.mavcrc import x25crc
from pyubx2 import UBXMessage

from drivers.codecs.kns_frames import KnsFrameCodec, pack_imu_frame, pack_rvs_frame
from drivers.codecs.mavlink import MavlinkCodec, MavlinkConfig, MavlinkEncoder
from drivers.codecs.nmea import NmeaCodec, encode_nmea
from drivers.codecs.ubx import UbxCodec, encode_nav_pvt, ubx_checksum
from drivers.counters import Reason
from drivers.samples import DopplerVelocity, GnssFix, ImuSample, RadarAltitude, TimeSync

FUZZ = settings(max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
KEY = bytes(range(32, 64))


@dataclass(frozen=True)
class Protocol:
    """A decoder under test with a pool of valid frames in stream order."""

    name: str
    make: Callable[[], object]
    link: str
    frames: tuple[bytes, ...]
    max_pending: int


def _gnss_fix(k: int) -> GnssFix:
    return GnssFix(
        t_device_s=0.0, t_rx_s=0.0, source="sim", valid=True, lat_rad=0.97 + 1e-6 * k, lon_rad=0.65,
        h_m=150.0 + k, h_msl_m=135.0 + k, v_ned_mps=(40.0, 5.0 * k, -1.0), sigma_h_m=1.5, sigma_v_m=2.5,
        sigma_vel_mps=0.1, fix_type=3, num_sats=12, ready=True, t_valid_s=43_200.0 + k,
    )


def _kns() -> Protocol:
    frames = []
    for k in range(10):
        frames.append(
            pack_imu_frame(counter=k, t_device_us=5000 * k, dtheta_b_rad=(1e-4, -1e-4 * k, 0.0),
                           dv_b_mps=(0.01 * k, 0.0, -0.049), interval_us=5000)
        )
        if k % 3 == 0:
            frames.append(pack_rvs_frame(counter=k // 3, t_device_us=5000 * k, height_m=100.0 + k, vx_a_mps=50.0,
                                         vz_a_mps=-0.5, flags=3))
    frames = tuple(frames)
    return Protocol("kns", lambda: KnsFrameCodec("kns"), "kns", frames, 48)


def _mavlink() -> Protocol:
    v2, v1, signed = MavlinkEncoder(1, 1), MavlinkEncoder(2, 1, mavlink1=True), MavlinkEncoder(3, 1, signing_key=KEY)
    frames: list[bytes] = []
    for k in range(4):
        imu = ImuSample(t_device_s=0.01 * k, t_rx_s=0, source="sim", omega_b_radps=(0.1, 0.0, -0.1 * k),
                        f_b_mps2=(0.5, 0.0, -9.8))
        for enc, sample in (
            (v2, imu),
            (v1, imu),
            (v2, _gnss_fix(k)),
            (v2, RadarAltitude(t_device_s=0.01 * k, t_rx_s=0, source="sim", height_m=120.0 + k)),
            (v1, DopplerVelocity(t_device_s=0.01 * k, t_rx_s=0, source="sim", vx_a_mps=50.0, vz_a_mps=k, quality=9)),
            (v2, TimeSync(t_device_s=0, t_rx_s=0, source="sim", tc1_ns=0, ts1_ns=10**9 * k)),
        ):
            frames.append(enc.encode(sample))
        frames.append(signed.encode(imu))
    frames.append(v2.pack(v2.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, 3, 0, 0, 4)))
    frames = tuple(frames)
    return Protocol("mavlink", lambda: MavlinkCodec("fc", config=MavlinkConfig(signing_key=KEY)), "fc", frames, 280)


def _ubx() -> Protocol:
    frames = [encode_nav_pvt(_gnss_fix(k)) for k in range(6)]
    frames.insert(3, UBXMessage("ACK", "ACK-ACK", 0, clsID=6, msgID=1).serialize())
    frames = tuple(frames)
    return Protocol("ubx", lambda: UbxCodec("gnss"), "gnss", frames, 4096 + 8)


def _nmea() -> Protocol:
    frames = []
    for k in range(5):
        text = encode_nmea(_gnss_fix(k), talker="GN")
        frames += [line + b"\n" for line in text.split(b"\n") if line]
    frames = tuple(frames)
    return Protocol("nmea", lambda: NmeaCodec("gnss"), "gnss", frames, 512)


@functools.cache
def protocols() -> dict[str, Protocol]:
    return {p.name: p for p in (_kns(), _mavlink(), _ubx(), _nmea())}


def _frames_nothing(proto: Protocol, junk: bytes) -> bool:
    """Whether ``junk`` alone is all garbage or pending (a cut frame plus noise can rebuild a frame)."""
    codec = proto.make()
    codec.feed(junk, 0.0)
    return codec.counters.get(proto.link, Reason.GARBAGE_BYTES) + codec.pending_bytes == len(junk)


def _junk(draw, proto: Protocol) -> bytes:
    junk = _junk_candidate(draw, proto)
    assume(_frames_nothing(proto, junk))
    return junk


def _junk_candidate(draw, proto: Protocol) -> bytes:
    kind = draw(st.sampled_from(["none", "random", "cut", "cut+noise", "corrupt"]))
    if kind == "random":
        return draw(st.binary(min_size=1, max_size=48))
    if kind.startswith("cut"):
        frame = draw(st.sampled_from(proto.frames))
        cut = frame[: draw(st.integers(1, len(frame) - 1))]
        return cut + draw(st.binary(min_size=1, max_size=48)) if kind == "cut+noise" else cut
    if kind == "corrupt":
        frame = bytearray(draw(st.sampled_from(proto.frames)))
        frame[draw(st.integers(0, len(frame) - 1))] ^= draw(st.integers(1, 255))
        return bytes(frame)
    return b""


def _chunks(draw, data: bytes) -> list[bytes]:
    cuts = sorted(draw(st.lists(st.integers(0, len(data)), max_size=16)))
    edges = [0, *cuts, len(data)]
    return [data[a:b] for a, b in zip(edges, edges[1:])]


def _feed(codec, chunks: list[bytes]) -> list:
    out = []
    for k, chunk in enumerate(chunks):
        out += codec.feed(chunk, float(k))
    return out


def _no_rx(samples: list) -> list:
    return [dataclasses.replace(s, t_rx_s=0.0) for s in samples]


NAMES = ["kns", "mavlink", "ubx", "nmea"]


@pytest.mark.parametrize("name", NAMES)
@FUZZ
@given(data=st.data())
def test_random_bytes_never_raise_and_are_all_accounted(name, data):
    proto = protocols()[name]
    stream = data.draw(st.binary(max_size=600))
    codec = proto.make()
    _feed(codec, _chunks(data.draw, stream))
    garbage = codec.counters.get(proto.link, Reason.GARBAGE_BYTES)
    assert garbage + codec.pending_bytes == len(stream)
    assert codec.pending_bytes <= proto.max_pending


@pytest.mark.parametrize("name", NAMES)
@FUZZ
@given(data=st.data())
def test_valid_frames_among_garbage_and_cut_frames_are_all_recovered(name, data):
    proto = protocols()[name]
    n = data.draw(st.integers(0, len(proto.frames)))
    valid = proto.frames[:n]
    junk = [_junk(data.draw, proto) for _ in range(n + 1)]
    stream = b"".join(j + f for j, f in zip(junk, valid)) + junk[-1]

    codec = proto.make()
    got = _feed(codec, _chunks(data.draw, stream))
    want = proto.make().feed(b"".join(valid), 0.0)

    assert _no_rx(got) == _no_rx(want)
    garbage = codec.counters.get(proto.link, Reason.GARBAGE_BYTES)
    assert garbage + codec.pending_bytes + sum(map(len, valid)) == len(stream)
    assert codec.counters.total(Reason.LOST_FRAMES) == 0
    if any(junk[:-1]):
        assert garbage > 0


@pytest.mark.parametrize("name", NAMES)
@FUZZ
@given(data=st.data())
def test_truncated_stream_keeps_at_most_one_frame_pending(name, data):
    proto = protocols()[name]
    stream = b"".join(proto.frames)
    stream = stream[: data.draw(st.integers(0, len(stream)))]
    codec = proto.make()
    _feed(codec, _chunks(data.draw, stream))
    assert codec.counters.get(proto.link, Reason.GARBAGE_BYTES) == 0
    assert codec.pending_bytes <= max(map(len, proto.frames))


# Well-formed frames (valid checksum) with arbitrary contents: a checksum does not make a
# receiver sane, so the decoders must survive any field values.

_MAPPED_MAVLINK = ("HIGHRES_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "RAW_IMU", "GPS_INPUT", "GPS_RAW_INT",
                   "GPS2_RAW", "DISTANCE_SENSOR", "OPTICAL_FLOW", "TIMESYNC")
_NMEA_FIELDS = st.text(st.sampled_from("0123456789.,-+ENSWAVMKTabc"), max_size=60)


def _total(counters) -> int:
    return sum(n for counts in counters.as_dict().values() for n in counts.values())


def _mavlink_frame(name: str, payload: bytes, seq: int) -> bytes:
    msg_type = getattr(mavlink, f"MAVLink_{name.lower()}_message")
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq, 1, 1, msg_type.id & 0xFFFF, msg_type.id >> 16)
    crc = x25crc(header[1:] + payload)
    crc.accumulate(bytes([msg_type.crc_extra]))
    return header + payload + struct.pack("<H", crc.crc)


def _nmea_sentence(body: str) -> bytes:
    x = 0
    for c in body.encode():
        x ^= c
    return f"${body}*{x:02X}\r\n".encode()


@st.composite
def _odd_frames(draw, name: str) -> list[bytes]:
    frames = []
    for k in range(draw(st.integers(1, 8))):
        if name == "kns":
            floats = draw(st.lists(st.floats(width=32), min_size=6, max_size=6))
            ints = draw(st.tuples(st.integers(0, 2**32 - 1), st.integers(0, 0xFFFF), st.integers(0, 2**64 - 1)))
            frames.append(pack_imu_frame(counter=k, t_device_us=ints[2], dtheta_b_rad=floats[:3],
                                         dv_b_mps=floats[3:], interval_us=ints[0], status=ints[1]))
        elif name == "mavlink":
            payload = draw(st.binary(min_size=1, max_size=255))
            frames.append(_mavlink_frame(draw(st.sampled_from(_MAPPED_MAVLINK)), payload, k))
        elif name == "ubx":
            body = b"\x01\x07\x5c\x00" + draw(st.binary(min_size=92, max_size=92))
            frames.append(b"\xb5\x62" + body + ubx_checksum(body))
        else:
            kind = draw(st.sampled_from(["GPGGA", "GPRMC", "GPVTG", "GPGST"]))
            frames.append(_nmea_sentence(kind + "," + draw(_NMEA_FIELDS)))
    return frames


@pytest.mark.parametrize("name", NAMES)
@FUZZ
@given(data=st.data())
def test_well_formed_frames_with_arbitrary_contents_never_raise(name, data):
    frames = data.draw(_odd_frames(name))
    codec = protocols()[name].make()
    for frame in frames:
        before = _total(codec.counters)
        codec.feed(frame, 0.0)
        if name != "nmea":  # an NMEA sentence may only open an epoch
            assert _total(codec.counters) > before  # accepted or rejected with a reason, never silent
