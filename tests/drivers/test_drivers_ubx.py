"""UBX NAV-PVT built with pyubx2's UBXMessage: scaling, fix types, flags, rejections."""

from __future__ import annotations

import math

import pytest
from pyubx2 import UBXMessage

from drivers.codecs.ubx import UbxCodec, encode_nav_pvt
from drivers.counters import Reason
from drivers.samples import GnssFix

SRC = "gnss/NAV-PVT"


def nav_pvt(**fields) -> bytes:
    values = dict(
        iTOW=345_600_250, year=2024, month=5, day=6, hour=0, min=0, second=0, validDate=1, validTime=1,
        fullyResolved=1, fixType=3, gnssFixOk=1, numSV=17, lon=-37.6123456, lat=55.7512345, height=150_250,
        hMSL=135_125, hAcc=1_500, vAcc=2_750, velN=10_250, velE=-2_125, velD=375, gSpeed=10_468, headMot=348.3,
        sAcc=120, headAcc=1.5, pDOP=1.2,
    )
    values.update(fields)
    return UBXMessage("NAV", "NAV-PVT", 0, **values).serialize()


def decode(data: bytes):
    codec = UbxCodec("gnss")
    return codec.feed(data, 2.0), codec


def test_nav_pvt_position_velocity_accuracy_and_time_in_si():
    (f,), codec = decode(nav_pvt())
    assert isinstance(f, GnssFix) and f.source == SRC and f.t_rx_s == 2.0
    assert f.lat_rad == pytest.approx(math.radians(55.7512345), abs=1e-12)
    assert f.lon_rad == pytest.approx(math.radians(-37.6123456), abs=1e-12)
    assert (f.h_m, f.h_msl_m) == (150.25, 135.125)
    assert f.v_ned_mps == (10.25, -2.125, 0.375)
    assert (f.sigma_h_m, f.sigma_v_m, f.sigma_vel_mps) == (1.5, 2.75, 0.12)
    assert (f.fix_type, f.num_sats, f.valid, f.ready) == (3, 17, True, True)
    assert (f.t_device_s, f.t_valid_s) == (345_600.25, 345_600.25)
    assert codec.counters.as_dict() == {SRC: {"accepted": 1}}


@pytest.mark.parametrize(
    ("fields", "fix_type"),
    [({"diffSoln": 1}, 4), ({"carrSoln": 1}, 5), ({"carrSoln": 2}, 6), ({"fixType": 4}, 3)],
)
def test_fix_type_maps_to_mavlink_scale(fields, fix_type):
    (f,), _ = decode(nav_pvt(**fields))
    assert f.fix_type == fix_type


@pytest.mark.parametrize("ubx_fix_type", [0, 1, 2, 5])
def test_fix_below_3d_rejected_as_too_low(ubx_fix_type):
    out, codec = decode(nav_pvt(fixType=ubx_fix_type))
    assert out == [] and codec.counters.get(SRC, Reason.FIX_TOO_LOW) == 1


def test_flags_set_valid_and_ready():
    (bad_fix, bad_llh, no_time), _ = decode(nav_pvt(gnssFixOk=0) + nav_pvt(invalidLlh=1) + nav_pvt(validTime=0))
    assert (bad_fix.valid, bad_llh.valid, no_time.valid) == (False, False, True)
    assert no_time.ready is False and bad_fix.ready is True


def test_checksum_error_counted_and_next_frame_recovered():
    bad = bytearray(nav_pvt())
    bad[30] ^= 0x40
    out, codec = decode(b"\xb5" + bytes(bad) + nav_pvt(iTOW=1000))
    assert [f.t_device_s for f in out] == [1.0]
    assert codec.counters.get("gnss", Reason.CRC) == 1
    assert codec.counters.get("gnss", Reason.GARBAGE_BYTES) == 1 + len(bad)


def test_other_ubx_messages_are_ignored():
    ack = UBXMessage("ACK", "ACK-ACK", 0, clsID=6, msgID=1).serialize()
    out, codec = decode(ack + nav_pvt())
    assert len(out) == 1 and codec.counters.get("gnss", Reason.IGNORED) == 1


def test_implausible_position_rejected():
    out, codec = decode(nav_pvt(height=60_000_000) + nav_pvt(lat=95.0))
    assert out == [] and codec.counters.get(SRC, Reason.OUT_OF_RANGE) == 2


def test_encode_nav_pvt_round_trip():
    fix = GnssFix(
        t_device_s=0.0, t_rx_s=0.0, source="sim", valid=True, lat_rad=-0.5, lon_rad=2.5, h_m=812.345,
        h_msl_m=790.0, v_ned_mps=(-30.5, 44.25, -1.5), sigma_h_m=0.9, sigma_v_m=1.7, sigma_vel_mps=0.05,
        fix_type=3, num_sats=21, ready=True, t_valid_s=86_400.5,
    )
    (f,), _ = decode(encode_nav_pvt(fix))
    assert (f.lat_rad, f.lon_rad) == (pytest.approx(-0.5, abs=2e-9), pytest.approx(2.5, abs=2e-9))
    assert (f.h_m, f.h_msl_m, f.v_ned_mps) == (812.345, 790.0, (-30.5, 44.25, -1.5))
    assert (f.sigma_h_m, f.sigma_v_m, f.sigma_vel_mps, f.num_sats, f.t_valid_s) == (0.9, 1.7, 0.05, 21, 86_400.5)
