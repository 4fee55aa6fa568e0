"""MAVLink codec: every SPEC 4.1 message built with pymavlink's own encoders, units and scaling checked."""

from __future__ import annotations

import logging
import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.codecs.mavlink import MavlinkCodec, MavlinkConfig, MavlinkEncoder, RawImuScale
from drivers.counters import Reason
from drivers.samples import DopplerVelocity, GnssFix, ImuSample, RadarAltitude, TimeSync
from drivers.validation import G0_MPS2

KEY = bytes(range(32))


class Sender:
    """A pymavlink sender: ``frame(name, *fields)`` packs ``<name>_encode(*fields)``."""

    def __init__(self, sysid: int = 1, compid: int = 1, *, mavlink1: bool = False, key: bytes | None = None) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mavlink1 = mavlink1
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True

    def frame(self, name: str, *fields, **kw) -> bytes:
        data = getattr(self.mav, f"{name}_encode")(*fields, **kw).pack(self.mav, force_mavlink1=self.mavlink1)
        self.mav.seq = (self.mav.seq + 1) % 256
        return data


def highres(tx: Sender, t_us: int = 1_000_000, acc=(0.1, -0.2, -9.8), gyro=(0.01, 0.02, -0.03), updated=0x3F, id=0):
    return tx.frame("highres_imu", t_us, *acc, *gyro, 0, 0, 0, 1013.0, 0, 0, 25.0, updated, id)


def decode(data: bytes, **config):
    codec = MavlinkCodec("fc", config=MavlinkConfig(**config))
    return codec.feed(data, 5.0), codec


@pytest.mark.parametrize("mavlink1", [False, True])
def test_highres_imu_rates_in_si_and_dt_from_device_time(mavlink1):
    tx = Sender(mavlink1=mavlink1)
    (a, b), codec = decode(highres(tx, 1_000_000) + highres(tx, 1_004_000))
    assert isinstance(a, ImuSample) and a.source == "fc/HIGHRES_IMU:0"
    assert (a.t_device_s, a.t_rx_s, a.dt_s, b.dt_s) == (1.0, 5.0, None, pytest.approx(0.004))
    assert a.f_b_mps2 == pytest.approx((0.1, -0.2, -9.8), rel=1e-6)
    assert a.omega_b_radps == pytest.approx((0.01, 0.02, -0.03), rel=1e-6)
    assert a.dtheta_b_rad is None and a.valid


def test_highres_imu_without_all_acc_gyro_updates_is_invalid():
    (s,), _ = decode(highres(Sender(), updated=0x07))
    assert not s.valid


@pytest.mark.parametrize("name", ["scaled_imu", "scaled_imu2", "scaled_imu3"])
def test_scaled_imu_mg_and_mrad_per_s(name):
    tx = Sender()
    (s,), _ = decode(tx.frame(name, 2500, 1000, -500, -1000, 1000, 0, -2000, 0, 0, 0))
    assert s.source == f"fc/{name.upper()}" and s.t_device_s == 2.5
    assert s.f_b_mps2 == pytest.approx((G0_MPS2, -0.5 * G0_MPS2, -G0_MPS2))
    assert s.omega_b_radps == pytest.approx((1.0, 0.0, -2.0))


def test_raw_imu_uses_the_configured_scale():
    tx = Sender()
    frame = tx.frame("raw_imu", 3_000_000, 100, 0, -200, 50, 0, 0, 0, 0, 0, 2)
    (s,), _ = decode(frame)
    assert s.source == "fc/RAW_IMU:2" and s.t_device_s == 3.0
    assert s.f_b_mps2 == pytest.approx((0.1 * G0_MPS2, 0.0, -0.2 * G0_MPS2))
    (s,), _ = decode(frame, raw_imu_scale=RawImuScale(accel_mps2_per_lsb=0.01, gyro_radps_per_lsb=0.001))
    assert s.f_b_mps2 == pytest.approx((1.0, 0.0, -2.0)) and s.omega_b_radps == pytest.approx((0.05, 0.0, 0.0))


def gps_input(tx: Sender, *, ignore=0, fix_type=3, lat=557512345, lon=376123456, alt=135.5):
    return tx.frame(
        "gps_input", 7_000_000, 1, ignore, 345_600_250, 2300, fix_type, lat, lon, alt, 0.8, 1.2,
        12.5, -3.25, 0.5, 0.15, 1.4, 2.6, 14,
    )


def test_gps_input_position_velocity_accuracies_and_week_time():
    (f,), _ = decode(gps_input(Sender()), geoid_undulation_m=14.25)
    assert isinstance(f, GnssFix) and f.source == "fc/GPS_INPUT:1"
    assert f.lat_rad == pytest.approx(math.radians(55.7512345), abs=1e-12)
    assert f.lon_rad == pytest.approx(math.radians(37.6123456), abs=1e-12)
    assert (f.h_msl_m, f.h_m) == (135.5, 149.75)
    assert f.v_ned_mps == pytest.approx((12.5, -3.25, 0.5))
    assert (f.sigma_h_m, f.sigma_v_m, f.sigma_vel_mps) == pytest.approx((1.4, 2.6, 0.15))
    assert (f.fix_type, f.num_sats, f.ready, f.valid) == (3, 14, True, True)
    assert (f.t_device_s, f.t_valid_s) == (7.0, 345_600.25)


def test_gps_input_ignore_flags_blank_the_fields():
    ignore = (
        mavlink.GPS_INPUT_IGNORE_FLAG_VEL_VERT
        | mavlink.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY
        | mavlink.GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY
    )
    (f,), _ = decode(gps_input(Sender(), ignore=ignore))
    assert f.v_ned_mps == pytest.approx((12.5, -3.25, None)) and f.v_ned_mps[2] is None
    assert (f.sigma_vel_mps, f.sigma_v_m, f.sigma_h_m) == (None, None, pytest.approx(1.4))
    (f,), _ = decode(gps_input(Sender(), ignore=mavlink.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ | mavlink.GPS_INPUT_IGNORE_FLAG_ALT))
    assert f.v_ned_mps is None and f.h_m is None and f.h_msl_m is None


@pytest.mark.parametrize("name", ["gps_raw_int", "gps2_raw"])
def test_gps_raw_speed_and_course_give_horizontal_velocity_only(name):
    tx = Sender()
    if name == "gps_raw_int":
        frame = tx.frame(name, 9_000_000, 3, -338_000_000, 1_512_000_000, 50_000, 90, 150, 2000, 9000, 11,
                         alt_ellipsoid=72_500, h_acc=1800, v_acc=3100, vel_acc=250)
    else:
        frame = tx.frame(name, 9_000_000, 3, -338_000_000, 1_512_000_000, 50_000, 90, 150, 2000, 9000, 11, 0, 0,
                         alt_ellipsoid=72_500, h_acc=1800, v_acc=3100, vel_acc=250)
    (f,), _ = decode(frame)
    assert f.source == f"fc/{name.upper()}"
    assert f.lat_rad == pytest.approx(math.radians(-33.8)) and f.lon_rad == pytest.approx(math.radians(151.2))
    assert (f.h_msl_m, f.h_m) == (50.0, 72.5)
    vn, ve, vd = f.v_ned_mps
    assert (vn, ve, vd) == (pytest.approx(0.0, abs=1e-12), pytest.approx(20.0), None)
    assert (f.sigma_h_m, f.sigma_v_m, f.sigma_vel_mps) == pytest.approx((1.8, 3.1, 0.25))
    assert (f.t_device_s, f.t_valid_s, f.num_sats) == (9.0, 9.0, 11)


def test_gps_raw_int_without_alt_ellipsoid_uses_msl_plus_undulation():
    tx = Sender(mavlink1=True)
    frame = tx.frame("gps_raw_int", 1, 3, 0, 0, 100_000, 90, 150, 1000, 18000, 255)
    (f,), _ = decode(frame, geoid_undulation_m=-20.0)
    assert (f.h_msl_m, f.h_m, f.sigma_h_m, f.num_sats) == (100.0, 80.0, None, None)
    assert f.v_ned_mps[:2] == pytest.approx((-10.0, 0.0), abs=1e-9)


def test_a_fix_sent_again_is_a_duplicate_not_a_frozen_receiver(caplog):
    # ArduPilot re-sends GPS_RAW_INT when its stream phase slips: same time_usec, new seq
    tx = Sender()
    fix = [1_000_000, 3, 473_000_000, 85_000_000, 500_000, 90, 150, 1000, 9000, 12]
    frames = [tx.frame("gps_raw_int", *fix), tx.frame("gps_raw_int", *fix)]
    fix[0] += 200_000
    frames.append(tx.frame("gps_raw_int", *fix))
    with caplog.at_level(logging.INFO, logger="drivers.counters"):
        out, codec = decode(b"".join(frames))
    assert [f.t_device_s for f in out] == [1.0, 1.2]
    assert codec.counters.get("fc/GPS_RAW_INT", Reason.DUPLICATE) == 1
    assert codec.counters.get("fc", Reason.DUPLICATE) == 0        # not a repeated frame
    # normal autopilot behaviour: said at info level, not a warning in a nominal flight
    (rec,) = [r for r in caplog.records if "duplicate" in r.getMessage()]
    assert rec.levelno == logging.INFO and "sent its last fix again" in rec.getMessage()


def test_gps_raw_int_unknown_speed_gives_no_velocity():
    (f,), _ = decode(Sender().frame("gps_raw_int", 1, 3, 0, 0, 0, 90, 150, 65535, 65535, 9))
    assert f.v_ned_mps is None


def distance(tx: Sender, cm: int, orientation=mavlink.MAV_SENSOR_ROTATION_PITCH_270, quality=100):
    return tx.frame(
        "distance_sensor", 4200, 20, 60000, cm, mavlink.MAV_DISTANCE_SENSOR_RADAR, 3, orientation, 255,
        signal_quality=quality,
    )


def test_distance_sensor_looking_down_gives_radar_altitude_in_m():
    tx = Sender()
    out, codec = decode(distance(tx, 12345) + distance(tx, 10) + distance(tx, 500, quality=1))
    assert [(s.height_m, s.valid) for s in out] == [(123.45, True), (0.1, False), (5.0, False)]
    assert isinstance(out[0], RadarAltitude) and out[0].source == "fc/DISTANCE_SENSOR:3" and out[0].t_device_s == 4.2
    out, codec = decode(distance(tx, 500, orientation=mavlink.MAV_SENSOR_ROTATION_NONE))
    assert out == [] and codec.counters.get("fc/DISTANCE_SENSOR:3", Reason.WRONG_ORIENTATION) == 1


def test_optical_flow_metric_fields_are_the_rvs_mapping():
    tx = Sender()
    good = tx.frame("optical_flow", 8_000_000, 4, 0, 0, 45.5, -1.25, 180, 95.0)
    no_height = tx.frame("optical_flow", 8_100_000, 4, 0, 0, 45.0, -1.0, 0, -1.0)
    (v, h, v2), _ = decode(good + no_height)
    assert isinstance(v, DopplerVelocity) and v.source == "fc/OPTICAL_FLOW:4"
    assert (v.vx_a_mps, v.vz_a_mps, v.quality, v.valid, v.t_device_s) == (45.5, -1.25, 180, True, 8.0)
    assert isinstance(h, RadarAltitude) and h.height_m == 95.0 and h.valid
    assert isinstance(v2, DopplerVelocity) and not v2.valid


def test_timesync_request_and_reply_keep_the_peer_clock():
    tx = Sender()
    (req, rep), _ = decode(tx.frame("timesync", 0, 5_000_000_000) + tx.frame("timesync", 7_000_000_000, 123))
    assert isinstance(req, TimeSync) and (req.tc1_ns, req.ts1_ns, req.t_device_s) == (0, 5_000_000_000, 5.0)
    assert (rep.tc1_ns, rep.ts1_ns, rep.t_device_s) == (7_000_000_000, 123, 7.0)


def test_other_messages_are_counted_ignored():
    out, codec = decode(Sender().frame("heartbeat", 6, 8, 0, 0, 4, 3))
    assert out == [] and codec.counters.get("fc", Reason.IGNORED) == 1


def test_signed_frames_verified_and_bad_replayed_or_unsigned_rejected():
    signed = Sender(key=KEY)
    good = highres(signed, 1_000_000)
    forged = bytearray(highres(signed, 1_001_000))
    forged[-1] ^= 0xFF  # signature bytes are outside the CRC
    later = highres(signed, 1_002_000)
    unsigned = highres(Sender(), 1_003_000)
    out, codec = decode(good + bytes(forged) + good + later + unsigned, signing_key=KEY, require_signing=True)
    assert [s.t_device_s for s in out] == [1.0, 1.002]
    assert codec.counters.get("fc", Reason.BAD_SIGNATURE) == 2  # forged, replayed
    assert codec.counters.get("fc", Reason.UNSIGNED) == 1
    out, _ = decode(good + unsigned, signing_key=KEY)
    assert len(out) == 2  # unsigned allowed unless required
    out, _ = decode(good + bytes(forged))
    assert len(out) == 2  # without a key signatures are not checked


def test_forged_frame_does_not_lock_out_the_genuine_stream():
    signed = Sender(key=KEY)
    genuine = [highres(signed, 1_000_000 + k) for k in range(3)]
    forged = bytearray(genuine[0])
    forged[-7:-13:-1] = b"\xff" * 6  # timestamp far in the future, signature wrong
    out, codec = decode(genuine[0] + bytes(forged) + genuine[1] + genuine[2], signing_key=KEY)
    assert len(out) == 3 and codec.counters.get("fc", Reason.BAD_SIGNATURE) == 1


def test_without_a_key_a_cut_signature_does_not_swallow_the_next_frame():
    signed = Sender(key=KEY)
    cut = highres(signed, 1_000_000)[:-5]  # header, payload and CRC intact, signature cut
    out, codec = decode(cut + highres(Sender(), 2_000_000) + highres(Sender(), 3_000_000))
    assert [s.t_device_s for s in out] == [1.0, 2.0, 3.0]
    assert codec.counters.get("fc", Reason.GARBAGE_BYTES) == 0


def test_require_signing_needs_a_key():
    with pytest.raises(ValueError):
        MavlinkCodec("fc", config=MavlinkConfig(require_signing=True))


def test_source_filter_by_system_and_component():
    data = highres(Sender(1, 1)) + highres(Sender(2, 1)) + highres(Sender(1, 191))
    out, codec = decode(data, allowed_systems=frozenset({1}), allowed_components=frozenset({1}))
    assert len(out) == 1 and codec.counters.get("fc", Reason.BAD_SOURCE) == 2


def test_sequence_gaps_count_lost_frames():
    tx = Sender()
    frames = [highres(tx, 1_000_000 + 1000 * k) for k in range(10)]
    out, codec = decode(b"".join(frames[:3] + frames[6:]))
    assert len(out) == 7 and codec.counters.get("fc", Reason.LOST_FRAMES) == 3


def test_crc_error_counted_and_following_frames_recovered():
    tx = Sender()
    bad = bytearray(highres(tx))
    bad[15] ^= 0x10
    out, codec = decode(b"\x00\x01" + bytes(bad) + highres(tx) + gps_input(tx))
    assert len(out) == 2 and codec.counters.get("fc", Reason.CRC) == 1
    assert codec.counters.get("fc", Reason.GARBAGE_BYTES) == 2 + len(bad)


IMU_SRC, GPS_SRC = "fc/HIGHRES_IMU:0", "fc/GPS_INPUT:1"


@pytest.mark.parametrize(
    ("frame", "source", "reason", "n_out"),
    [
        (lambda tx: highres(tx, acc=(math.nan, 0, 0)), IMU_SRC, Reason.NON_FINITE, 0),
        (lambda tx: highres(tx, gyro=(0, math.inf, 0)), IMU_SRC, Reason.NON_FINITE, 0),
        (lambda tx: highres(tx, acc=(0, 0, -51 * G0_MPS2)), IMU_SRC, Reason.OUT_OF_RANGE, 0),
        (lambda tx: highres(tx, gyro=(math.radians(2100), 0, 0)), IMU_SRC, Reason.OUT_OF_RANGE, 0),
        (lambda tx: gps_input(tx, fix_type=2), GPS_SRC, Reason.FIX_TOO_LOW, 0),
        (lambda tx: gps_input(tx, lat=910_000_000), GPS_SRC, Reason.OUT_OF_RANGE, 0),
        (lambda tx: gps_input(tx, alt=math.nan), GPS_SRC, Reason.NON_FINITE, 0),
        # the velocity is rejected, the height of the same message kept
        (lambda tx: tx.frame("optical_flow", 1, 0, 0, 0, math.inf, 0.0, 200, 10.0), "fc/OPTICAL_FLOW:0",
         Reason.NON_FINITE, 1),
    ],
)
def test_implausible_values_rejected_by_reason(frame, source, reason, n_out):
    out, codec = decode(frame(Sender()))
    assert len(out) == n_out and codec.counters.get(source, reason) == 1


def test_encoder_round_trip_every_sample_type():
    enc = MavlinkEncoder(1, 1, geoid_undulation_m=10.0)
    imu = ImuSample(t_device_s=2.0, t_rx_s=0, source="x", dtheta_b_rad=(0.001, 0, 0), dv_b_mps=(0, 0, -0.098), dt_s=0.01)
    fix = GnssFix(
        t_device_s=3.0, t_rx_s=0, source="x", lat_rad=0.97, lon_rad=0.65, h_m=160.0, v_ned_mps=(10.0, 5.0, None),
        sigma_h_m=1.5, fix_type=3, num_sats=10, ready=True, t_valid_s=1234.5,
    )
    height = RadarAltitude(t_device_s=4.0, t_rx_s=0, source="x", height_m=321.09)
    doppler = DopplerVelocity(t_device_s=5.0, t_rx_s=0, source="x", vx_a_mps=50.0, vz_a_mps=-2.0, quality=200)
    sync = TimeSync(t_device_s=0, t_rx_s=0, source="x", tc1_ns=0, ts1_ns=99)
    out, codec = decode(b"".join(enc.encode(s) for s in (imu, fix, height, doppler, sync)), geoid_undulation_m=10.0)
    i, g, h, d, t = out
    assert i.omega_b_radps == pytest.approx((0.1, 0, 0), rel=1e-6) and i.f_b_mps2 == pytest.approx((0, 0, -9.8))
    assert (g.lat_rad, g.lon_rad) == (pytest.approx(0.97, abs=2e-9), pytest.approx(0.65, abs=2e-9))
    assert (g.h_m, g.h_msl_m, g.v_ned_mps, g.sigma_h_m, g.sigma_v_m) == (160.0, 150.0, (10.0, 5.0, None), 1.5, None)
    assert (g.t_valid_s, g.num_sats) == (1234.5, 10)
    assert (h.height_m, h.t_device_s) == (321.09, 4.0)
    assert (d.vx_a_mps, d.vz_a_mps, d.quality) == (50.0, -2.0, 200)
    assert (t.tc1_ns, t.ts1_ns) == (0, 99)
    assert codec.counters.get("fc", Reason.LOST_FRAMES) == 0


def test_datagram_codec_keeps_a_bad_frame_inside_its_datagram():
    """Over UDP each datagram is whole: a start byte inside a rejected frame cannot take
    in the next datagram's frame, so every bad frame is counted as itself."""
    key = bytes(range(32))
    good = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    good.signing.secret_key, good.signing.sign_outgoing = key, True
    bad = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    bad.signing.secret_key, bad.signing.sign_outgoing = bytes(32), True
    codec = MavlinkCodec("fc", config=MavlinkConfig(signing_key=key, datagrams=True))
    # a datagram ending in a start byte whose header promises more than it holds
    codec.feed(bad.timesync_encode(0, 1).pack(bad) + b"\xfd\x20\x00", 0.0)
    assert codec.pending_bytes == 0
    out = codec.feed(good.timesync_encode(0, 2).pack(good), 0.1)
    assert [type(x) for x in out] == [TimeSync]
    assert codec.counters.get("fc", "bad_signature") == 1
    assert codec.counters.get("fc", "truncated") == 1


def test_a_stream_joined_mid_frame_is_no_warning_later_garbage_is(caplog):
    # GIVEN a UDP stream whose first datagram begins with the tail of a frame queued before
    # the socket opened (ArduCopter SITL's --serial1 udpclient, issue 17)
    tx = Sender()
    codec = MavlinkCodec("fc", config=MavlinkConfig(datagrams=True))
    tail = highres(tx)[-6:]
    with caplog.at_level("INFO", logger="drivers.counters"):
        out = codec.feed(tail + highres(tx, 1_005_000), 5.0)
        # THEN its bytes are counted, said at info level, and the frame after them decoded
        assert len(out) == 1 and codec.counters.get("fc", Reason.GARBAGE_BYTES) == 6
        assert [r.levelname for r in caplog.records] == ["INFO"]
        # WHEN bytes of no frame come once the stream is in step: a warning, as before
        codec.feed(b"\x01\x02\x03" + highres(tx, 1_010_000), 5.01)
    assert [r.levelname for r in caplog.records] == ["INFO", "WARNING"]
    assert codec.counters.get("fc", Reason.GARBAGE_BYTES) == 9


def test_many_bytes_of_no_frame_before_the_first_are_a_warning(caplog):
    # GIVEN the wrong protocol on the port: more than a frame's worth of bytes, no frame
    codec = MavlinkCodec("fc", config=MavlinkConfig(datagrams=True))
    with caplog.at_level("INFO", logger="drivers.counters"):
        for k in range(3):
            codec.feed(b"$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47\r\n" * 2,
                       5.0 + k)
    assert "WARNING" in [r.levelname for r in caplog.records]


def test_scaled_pressure_is_a_barometer_in_pa():
    from drivers.samples import BaroPressure
    tx = Sender()
    out, codec = decode(tx.frame("scaled_pressure", 12_345, 945.25, 0.1, 2871))
    assert len(out) == 1 and isinstance(out[0], BaroPressure)
    b = out[0]
    assert (b.source, b.t_device_s, b.pressure_pa, b.temperature_c) == (
        "fc/SCALED_PRESSURE", 12.345, pytest.approx(94525.0), pytest.approx(28.71))
    out, _ = decode(tx.frame("scaled_pressure", 1, float("nan"), 0.0, 2000))
    assert out == []                                                   # non-finite: rejected


def test_highres_imu_abs_pressure_is_a_barometer_at_most_at_10_hz():
    from drivers.samples import BaroPressure
    # GIVEN ArduPilot's HIGHRES_IMU at 200 Hz with abs_pressure and temperature (0x1FFF)
    tx = Sender()
    codec = MavlinkCodec("fc")
    got = []
    for k in range(100):                                          # 0.5 s
        got += codec.feed(tx.frame("highres_imu", 1_000_000 + 5_000 * k, 0.1, -0.2, -9.8,
                                   0.01, 0.02, -0.03, 0, 0, 0, 945.0 + 0.01 * k, 0, 600.0,
                                   28.5, 0x1FFF, 0), 1.0 + 0.005 * k)
    baro = [s for s in got if isinstance(s, BaroPressure)]
    # THEN every IMU sample, and a barometer every 0.1 s of device time
    assert sum(isinstance(s, ImuSample) for s in got) == 100
    assert [round(b.t_device_s, 3) for b in baro] == [1.0, 1.1, 1.2, 1.3, 1.4]
    assert baro[1].pressure_pa == pytest.approx(94520.0, abs=0.1)
    assert baro[0].source == "fc/HIGHRES_IMU:0/baro" and baro[0].temperature_c == pytest.approx(28.5)
    # AND without the abs_pressure bit (0x3F: acc and gyro only) no barometer
    out, _ = decode(highres(tx))
    assert not any(isinstance(s, BaroPressure) for s in out)
