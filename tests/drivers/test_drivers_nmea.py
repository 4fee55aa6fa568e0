"""NMEA GGA/RMC/VTG/GST built with pynmeagps' NMEAMessage, assembled per epoch."""

from __future__ import annotations

import datetime
import math

import pytest
from pynmeagps import NMEAMessage

from drivers.codecs.nmea import NmeaCodec, NmeaConfig, encode_nmea, nmea_checksum_ok
from drivers.counters import Reason
from drivers.samples import GnssFix

SRC = "gnss/NMEA"
T = datetime.time(12, 34, 56, 500_000)
T_S = 12 * 3600 + 34 * 60 + 56.5


def gga(t=T, quality=1, lat=55.75, lon=37.6, alt=135.5, sep=14.25):
    return NMEAMessage(
        "GN", "GGA", 0, time=t, lat=lat, NS="N" if lat >= 0 else "S", lon=lon, EW="E" if lon >= 0 else "W",
        quality=quality, numSV=11, HDOP=0.8, alt=alt, altUnit="M", sep=sep, sepUnit="M",
    ).serialize()


def rmc(t=T, status="A", spd=10.0, cog=90.0):
    return NMEAMessage(
        "GN", "RMC", 0, time=t, status=status, lat=55.75, NS="N", lon=37.6, EW="E", spd=spd, cog=cog,
        date=datetime.date(2024, 5, 6), posMode="A",
    ).serialize()


def vtg(kmh=36.0, cog=180.0):
    return NMEAMessage(
        "GN", "VTG", 0, cogt=cog, cogtUnit="T", cogmUnit="M", sogn=kmh / 1.852, sognUnit="N", sogk=kmh,
        sogkUnit="K", posMode="A",
    ).serialize()


def gst(t=T):
    return NMEAMessage(
        "GN", "GST", 0, time=t, rangeRms=1.0, stdMajor=2.0, stdMinor=1.0, orient=10.0, stdLat=1.2, stdLong=1.6,
        stdAlt=2.5,
    ).serialize()


def decode(data: bytes, **config):
    codec = NmeaCodec("gnss", config=NmeaConfig(**config))
    return codec.feed(data, 3.0), codec


def test_one_fix_per_epoch_with_units_converted():
    (f,), codec = decode(rmc() + vtg() + gga() + gst())
    assert isinstance(f, GnssFix) and f.source == SRC and f.t_rx_s == 3.0
    assert (f.lat_rad, f.lon_rad) == (pytest.approx(math.radians(55.75)), pytest.approx(math.radians(37.6)))
    assert (f.h_msl_m, f.h_m) == (135.5, 149.75)
    vn, ve, vd = f.v_ned_mps  # VTG wins over RMC: 36 km/h due south
    assert (vn, ve, vd) == (pytest.approx(-10.0), pytest.approx(0.0, abs=1e-9), None)
    assert f.sigma_h_m == pytest.approx(math.sqrt((1.2**2 + 1.6**2) / 2)) and f.sigma_v_m == 2.5
    assert (f.fix_type, f.num_sats, f.valid, f.ready, f.sigma_vel_mps) == (3, 11, True, True, None)
    assert (f.t_device_s, f.t_valid_s) == (T_S, T_S)
    assert codec.counters.as_dict() == {SRC: {"accepted": 1}}


def test_rmc_speed_in_knots_when_no_vtg():
    (f,), _ = decode(rmc(spd=10.0, cog=90.0) + gga(), expected_sentences=frozenset({"GGA", "RMC"}))
    assert f.v_ned_mps[:2] == pytest.approx((0.0, 10.0 * 1852 / 3600), abs=1e-9)


def test_incomplete_epoch_emitted_when_next_epoch_starts_with_its_own_receive_time():
    codec = NmeaCodec("gnss")
    assert codec.feed(rmc() + gga(), 1.0) == []
    t2 = datetime.time(12, 34, 57, 500_000)
    (f,) = codec.feed(rmc(t=t2), 2.0)
    assert f.t_valid_s == T_S and f.t_rx_s == 1.0 and f.sigma_h_m is None


def test_late_sentence_of_an_emitted_epoch_is_ignored():
    out, codec = decode(rmc() + gga() + gst(), expected_sentences=frozenset({"GGA", "RMC"}))
    assert len(out) == 1 and codec.counters.get("gnss", Reason.IGNORED) == 1


@pytest.mark.parametrize(("quality", "fix_type"), [(2, 4), (4, 6), (5, 5)])
def test_gga_quality_maps_to_fix_type(quality, fix_type):
    (f,), _ = decode(gga(quality=quality) + rmc() + vtg() + gst())
    assert f.fix_type == fix_type


def test_no_fix_and_rmc_only_epochs_rejected_as_too_low():
    t2 = datetime.time(12, 35, 0)
    out, codec = decode(gga(quality=0) + rmc(status="V") + vtg() + gst() + rmc(t=t2) + gga(t=datetime.time(12, 35, 1)))
    assert out == [] and codec.counters.get(SRC, Reason.FIX_TOO_LOW) == 2


def test_void_rmc_marks_fix_invalid():
    (f,), _ = decode(gga() + rmc(status="V") + vtg() + gst())
    assert not f.valid


def test_checksum_errors_counted_and_sentence_after_garbage_recovered():
    bad = bytearray(gga())
    bad[10] ^= 0x01
    data = b"\x00\xff$GP" + bytes(bad) + b"garbage\r\n" + rmc() + vtg() + gga() + gst()
    out, codec = decode(data)
    assert len(out) == 1
    assert codec.counters.get("gnss", Reason.CRC) == 1
    assert codec.counters.get("gnss", Reason.GARBAGE_BYTES) == 5 + len(bad) + 9


def test_checksum_rule():
    assert nmea_checksum_ok(gga().rstrip(b"\r\n"))
    assert not nmea_checksum_ok(b"$GPGGA,1,2")
    assert not nmea_checksum_ok(b"$GPGGA,1,2*ZZ")


def test_implausible_position_rejected():
    out, codec = decode(gga(alt=math.inf) + rmc() + vtg() + gst())
    assert out == [] and codec.counters.get(SRC, Reason.NON_FINITE) == 1


def test_encode_nmea_round_trip():
    fix = GnssFix(
        t_device_s=0.0, t_rx_s=0.0, source="sim", valid=True, lat_rad=math.radians(-33.8), lon_rad=math.radians(151.2),
        h_m=60.0, h_msl_m=38.5, v_ned_mps=(3.0, -4.0, None), sigma_h_m=0.8, sigma_v_m=1.9, fix_type=3, num_sats=9,
        ready=True, t_valid_s=3661.25,
    )
    (f,), _ = decode(encode_nmea(fix))
    assert (f.lat_rad, f.lon_rad) == (pytest.approx(fix.lat_rad, abs=1e-8), pytest.approx(fix.lon_rad, abs=1e-8))
    assert (f.h_m, f.h_msl_m, f.sigma_h_m, f.sigma_v_m, f.num_sats) == (60.0, 38.5, 0.8, 1.9, 9)
    assert f.v_ned_mps[:2] == pytest.approx((3.0, -4.0), abs=1e-3) and f.t_valid_s == 3661.25
