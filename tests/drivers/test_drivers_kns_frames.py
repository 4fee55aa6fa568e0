"""KNS IMU and RVS frames: golden bytes, round trips, counters, rejections."""

from __future__ import annotations

import math

import pytest

from drivers.codecs.kns_frames import (
    ImuStatus,
    KnsEncoder,
    KnsFrameCodec,
    RvsFlags,
    pack_imu_frame,
    pack_rvs_frame,
)
from drivers.counters import Reason
from drivers.samples import DopplerVelocity, ImuSample, RadarAltitude
from drivers.validation import G0_MPS2

# the examples of docs/protocols.md section 1.4, byte for byte
IMU_GOLDEN = bytes.fromhex(
    "a5 5a 01 1e 07 00 40 42 0f 00 00 00 00 00 6f 12 83 3a 6f 12 03 bb 6f 12 03 3a"
    "00 00 00 3f 00 00 00 00 17 d7 c8 bd 10 27 00 00 00 00 49 14 dd 91"
)
RVS_GOLDEN = bytes.fromhex(
    "a5 5a 02 0e 03 00 a0 25 26 00 00 00 00 00 00 00 f1 42 00 00 5d 42 00 00 40 bf"
    "03 c8 08 67 11 41"
)


def imu(counter: int, *, t_us: int | None = None, dtheta=(1e-3, -2e-3, 5e-4), dv=(0.5, 0.0, -0.0980665), dt_us=10_000, status=0):
    return pack_imu_frame(
        counter=counter,
        t_device_us=10_000 * counter if t_us is None else t_us,
        dtheta_b_rad=dtheta,
        dv_b_mps=dv,
        interval_us=dt_us,
        status=status,
    )


def test_golden_bytes_match_the_protocol_document():
    assert imu(7, t_us=1_000_000) == IMU_GOLDEN
    rvs = pack_rvs_frame(
        counter=3, t_device_us=2_500_000, height_m=120.5, vx_a_mps=55.25, vz_a_mps=-0.75, flags=3, quality=200
    )
    assert rvs == RVS_GOLDEN


def test_imu_frame_decodes_to_increments_in_si():
    codec = KnsFrameCodec("imu")
    (s,) = codec.feed(IMU_GOLDEN, t_rx_s=3.25)
    assert isinstance(s, ImuSample)
    assert (s.t_device_s, s.t_rx_s, s.source, s.valid, s.dt_s) == (1.0, 3.25, "imu/KNS_IMU", True, 0.01)
    assert s.dtheta_b_rad == pytest.approx((1e-3, -2e-3, 5e-4), rel=1e-7)
    assert s.dv_b_mps == pytest.approx((0.5, 0.0, -0.0980665), rel=1e-7)
    assert s.omega_b_radps is None and s.f_b_mps2 is None


def test_rvs_frame_decodes_to_height_and_antenna_velocity():
    h, v = KnsFrameCodec("rvs").feed(RVS_GOLDEN, 1.0)
    assert h == RadarAltitude(t_device_s=2.5, t_rx_s=1.0, source="rvs/KNS_RVS", valid=True, height_m=120.5)
    assert v == DopplerVelocity(
        t_device_s=2.5, t_rx_s=1.0, source="rvs/KNS_RVS", valid=True, vx_a_mps=55.25, vz_a_mps=-0.75, quality=200
    )


@pytest.mark.parametrize(
    ("flags", "height_valid", "velocity_valid"),
    [
        (RvsFlags.HEIGHT_VALID, True, False),
        (RvsFlags.VELOCITY_VALID, False, True),
        (RvsFlags.HEIGHT_VALID | RvsFlags.VELOCITY_VALID | RvsFlags.FAULT, False, False),
    ],
)
def test_rvs_flags_set_validity(flags, height_valid, velocity_valid):
    frame = pack_rvs_frame(counter=0, t_device_us=0, height_m=10.0, vx_a_mps=1.0, vz_a_mps=0.0, flags=flags)
    h, v = KnsFrameCodec("rvs").feed(frame, 0.0)
    assert (h.valid, v.valid) == (height_valid, velocity_valid)


def test_encoder_round_trip_numbers_frames():
    enc = KnsEncoder()
    codec = KnsFrameCodec("imu")
    samples = [
        ImuSample(
            t_device_s=0.005 * k,
            t_rx_s=0.0,
            source="x",
            dtheta_b_rad=(1e-5 * k, -2e-5, 3e-5),
            dv_b_mps=(0.01, 0.02 * k, -0.049),
            dt_s=0.005,
        )
        for k in range(1, 6)
    ]
    data = b"".join(enc.encode_imu(s) for s in samples)
    height = RadarAltitude(t_device_s=1.0, t_rx_s=0.0, source="x", height_m=250.0)
    velocity = DopplerVelocity(t_device_s=1.0, t_rx_s=0.0, source="x", vx_a_mps=60.0, vz_a_mps=1.5, quality=99)
    data += enc.encode_rvs(height, velocity)
    out = codec.feed(data, 9.0)
    assert len(out) == 7
    for got, want in zip(out[:5], samples):
        assert got.t_device_s == pytest.approx(want.t_device_s, abs=1e-6)
        assert got.dtheta_b_rad == pytest.approx(want.dtheta_b_rad, rel=1e-6)
        assert got.dv_b_mps == pytest.approx(want.dv_b_mps, rel=1e-6)
        assert got.dt_s == pytest.approx(0.005)
    assert out[5].height_m == 250.0 and (out[6].vx_a_mps, out[6].vz_a_mps, out[6].quality) == (60.0, 1.5, 99)
    assert codec.counters.get("imu/KNS_IMU", Reason.LOST_FRAMES) == 0


def test_crc_error_is_counted_and_the_next_frame_recovered():
    bad = bytearray(imu(0))
    bad[20] ^= 0x01
    codec = KnsFrameCodec("imu")
    out = codec.feed(bytes(bad) + imu(1), 0.0)
    assert len(out) == 1 and out[0].t_device_s == pytest.approx(0.01)
    assert codec.counters.get("imu", Reason.CRC) == 1
    assert codec.counters.get("imu", Reason.GARBAGE_BYTES) == len(bad)


def test_cut_frame_never_holds_back_the_next_good_frame():
    # the cut frame's claimed length reaches past the buffer: skipped as truncated, no waiting
    codec = KnsFrameCodec("kns")
    assert len(codec.feed(imu(0)[:10] + RVS_GOLDEN, 0.0)) == 2
    assert codec.counters.get("kns", Reason.TRUNCATED) == 1 and codec.pending_bytes == 0
    # the claimed length fits in the buffer: a failed CRC, then resynchronised
    assert len(codec.feed(imu(0)[:30] + imu(1), 0.0)) == 1
    assert codec.counters.get("kns", Reason.CRC) == 1 and codec.pending_bytes == 0


def test_counter_gap_duplicate_and_reset_are_counted():
    codec = KnsFrameCodec("imu")
    stream = imu(0) + imu(1) + imu(4) + imu(4) + imu(5) + imu(0, t_us=5) + imu(1, t_us=10_005)
    out = codec.feed(stream, 0.0)
    src = "imu/KNS_IMU"
    assert len(out) == 6
    assert codec.counters.get(src, Reason.LOST_FRAMES) == 2
    assert codec.counters.get(src, Reason.DUPLICATE) == 1
    assert codec.counters.get(src, Reason.COUNTER_RESET) == 1


def test_counter_wraps_without_a_gap():
    codec = KnsFrameCodec("imu")
    codec.feed(imu(0xFFFF, t_us=1) + imu(0, t_us=2), 0.0)
    assert codec.counters.get("imu/KNS_IMU", Reason.LOST_FRAMES) == 0


@pytest.mark.parametrize(
    ("kwargs", "reason"),
    [
        ({"dtheta": (math.nan, 0.0, 0.0)}, Reason.NON_FINITE),
        ({"dv": (0.0, math.inf, 0.0)}, Reason.NON_FINITE),
        ({"dv": (51 * G0_MPS2 * 0.01, 0.0, 0.0)}, Reason.OUT_OF_RANGE),
        ({"dtheta": (0.0, 0.0, -math.radians(2001) * 0.01)}, Reason.OUT_OF_RANGE),
        ({"dt_us": 0}, Reason.OUT_OF_RANGE),
    ],
)
def test_implausible_increments_are_rejected_by_reason(kwargs, reason):
    codec = KnsFrameCodec("imu")
    assert codec.feed(imu(0, **kwargs), 0.0) == []
    assert codec.counters.as_dict()["imu/KNS_IMU"] == {reason.value: 1}


def test_increments_at_the_limits_pass():
    dt = 0.01
    frame = imu(0, dtheta=(math.radians(1999) * dt, 0, 0), dv=(0, 0, -49.9 * G0_MPS2 * dt), dt_us=10_000)
    assert len(KnsFrameCodec("imu").feed(frame, 0.0)) == 1


def test_fault_status_marks_sample_invalid_and_warning_does_not():
    out = KnsFrameCodec("imu").feed(
        imu(0, status=ImuStatus.GYRO_FAULT, dtheta=(math.nan, 0, 0)) + imu(1, status=ImuStatus.TEMPERATURE_WARNING), 0.0
    )
    assert [s.valid for s in out] == [False, True]
    assert out[1].status == ImuStatus.TEMPERATURE_WARNING


def test_byte_by_byte_feed_gives_the_same_samples():
    data = b"\x00\xa5\x5a" + imu(0) + b"\xa5" + imu(1)
    whole = KnsFrameCodec("imu").feed(data, 0.0)
    codec = KnsFrameCodec("imu")
    split = [s for i in range(len(data)) for s in codec.feed(data[i : i + 1], 0.0)]
    assert split == whole and len(whole) == 2
    assert codec.counters.get("imu", Reason.GARBAGE_BYTES) == 4
