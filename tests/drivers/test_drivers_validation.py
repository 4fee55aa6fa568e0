"""Physical limits and per-source accounting."""

from __future__ import annotations

import math

import pytest

from drivers.counters import Counters, Reason
from drivers.samples import DopplerVelocity, GnssFix, ImuSample, RadarAltitude, TimeSync
from drivers.validation import G0_MPS2, Limits, check

COMMON = dict(t_device_s=1.0, t_rx_s=2.0, source="s")


def fix(**kw) -> GnssFix:
    values = dict(lat_rad=0.5, lon_rad=-2.0, h_m=100.0, v_ned_mps=(1.0, 2.0, None), fix_type=3, sigma_h_m=1.0)
    values.update(kw)
    return GnssFix(**COMMON, **values)


def rates(omega=(0.0, 0.0, 0.0), f=(0.0, 0.0, -G0_MPS2)) -> ImuSample:
    return ImuSample(**COMMON, omega_b_radps=omega, f_b_mps2=f)


def test_samples_are_immutable_and_slotted():
    s = rates()
    with pytest.raises(AttributeError):
        s.valid = False
    assert not hasattr(s, "__dict__")


@pytest.mark.parametrize(
    ("sample", "reason"),
    [
        (rates(), None),
        (rates(f=(0.0, 0.0, -50.0 * G0_MPS2)), None),
        (rates(f=(0.0, 50.1 * G0_MPS2, 0.0)), Reason.OUT_OF_RANGE),
        (rates(omega=(0.0, 0.0, -math.radians(2000.5))), Reason.OUT_OF_RANGE),
        (rates(omega=(math.nan, 0.0, 0.0)), Reason.NON_FINITE),
        (ImuSample(**COMMON, dtheta_b_rad=(0, 0, 0), dv_b_mps=(0, 0, 0), dt_s=None), Reason.OUT_OF_RANGE),
        (ImuSample(**COMMON, dtheta_b_rad=(0, 0, 0), dv_b_mps=(0, 0, 0), dt_s=-0.01), Reason.OUT_OF_RANGE),
        (ImuSample(**COMMON, dtheta_b_rad=(0, 0, 0), dv_b_mps=(0, 0, 0), dt_s=math.inf), Reason.NON_FINITE),
        (ImuSample(**COMMON), Reason.OUT_OF_RANGE),
        (fix(), None),
        (fix(lat_rad=math.pi / 2 + 1e-9), Reason.OUT_OF_RANGE),
        (fix(lon_rad=-math.pi - 1e-9), Reason.OUT_OF_RANGE),
        (fix(h_m=-1001.0), Reason.OUT_OF_RANGE),
        (fix(sigma_h_m=-1.0), Reason.OUT_OF_RANGE),
        (fix(v_ned_mps=(1.0, math.inf, None)), Reason.NON_FINITE),
        (fix(lat_rad=math.nan), Reason.NON_FINITE),
        (fix(fix_type=2), Reason.FIX_TOO_LOW),
        (fix(fix_type=1, valid=False, lat_rad=math.nan), Reason.FIX_TOO_LOW),
        (fix(valid=False, lat_rad=math.nan), None),  # invalid samples pass unchecked
        (RadarAltitude(**COMMON, height_m=-0.5), Reason.OUT_OF_RANGE),
        (RadarAltitude(**COMMON, height_m=math.nan), Reason.NON_FINITE),
        (RadarAltitude(**COMMON, height_m=math.nan, valid=False), None),
        (DopplerVelocity(**COMMON, vx_a_mps=1001.0, vz_a_mps=0.0), Reason.OUT_OF_RANGE),
        (DopplerVelocity(**COMMON, vx_a_mps=50.0, vz_a_mps=-math.inf), Reason.NON_FINITE),
        (TimeSync(**COMMON, tc1_ns=0, ts1_ns=1), None),
    ],
)
def test_check_by_sample_type(sample, reason):
    assert check(sample, Limits()) == reason


def test_limits_are_configurable():
    strict = Limits(max_f_mps2=2.0 * G0_MPS2, min_fix_type=4)
    assert check(rates(f=(0.0, 0.0, -3.0 * G0_MPS2)), strict) == Reason.OUT_OF_RANGE
    assert check(fix(fix_type=3), strict) == Reason.FIX_TOO_LOW
    assert check(fix(fix_type=2), Limits(min_fix_type=2)) is None


def test_counters_per_source_as_plain_dict():
    c = Counters()
    c.accept("fc/HIGHRES_IMU:0")
    c.accept("fc/HIGHRES_IMU:0")
    c.reject("fc", Reason.CRC)
    c.reject("fc", Reason.GARBAGE_BYTES, 17)
    c.reject("gnss/NMEA", Reason.CRC)
    assert c.as_dict() == {
        "fc/HIGHRES_IMU:0": {"accepted": 2},
        "fc": {"crc": 1, "garbage_bytes": 17},
        "gnss/NMEA": {"crc": 1},
    }
    assert (c.get("fc", Reason.CRC), c.get("nobody", Reason.CRC), c.total(Reason.CRC)) == (1, 0, 2)
    c.as_dict()["fc"]["crc"] = 99
    assert c.get("fc", "crc") == 1


def test_first_rejection_per_source_and_reason_is_logged_as_a_warning(caplog):
    c = Counters()
    with caplog.at_level("DEBUG", logger="drivers.counters"):
        c.reject("fc", Reason.CRC)
        c.reject("fc", Reason.CRC)
        c.reject("gnss", Reason.CRC)
        c.reject("fc", Reason.IGNORED)
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert warnings == ["fc: rejected 1 (crc)", "gnss: rejected 1 (crc)"]
    assert len(caplog.records) == 4


def test_a_receiver_without_a_fix_is_counted_but_not_warned_about(caplog):
    """Every boot and every GNSS outage has fixes below the minimum fix type (ArduPilot
    streams GPS_RAW_INT with fix_type 0-1 until its GPS locks): counted, the first logged
    at info level, not as a warning (issue 17: no WARNING in a nominal flight)."""
    c = Counters()
    with caplog.at_level("DEBUG", logger="drivers.counters"):
        c.reject("fc/GPS_RAW_INT", Reason.FIX_TOO_LOW)
        c.reject("fc/GPS_RAW_INT", Reason.FIX_TOO_LOW)
    assert c.get("fc/GPS_RAW_INT", Reason.FIX_TOO_LOW) == 2
    assert [(r.levelname, r.getMessage()) for r in caplog.records] == [
        ("INFO", "fc/GPS_RAW_INT: rejected 1 (fix_too_low)"),
        ("DEBUG", "fc/GPS_RAW_INT: rejected 1 (fix_too_low)")]
