"""MAVLink telemetry logs: the reader (through the daemon's MAVLink codec) and the replay.

GIVEN a tlog written here from KNS's own MAVLink encoder (HIGHRES_IMU at 50 Hz, GPS_INPUT
at 5 Hz, GLOBAL_POSITION_INT and ATTITUDE as the autopilot's solution) with garbage
between records and a frame with a broken CRC, and the shared real ArduCopter tlog
(telemetry rates, corrupt chunks, an autopilot reboot),
WHEN they are read and replayed,
THEN corrupt stretches and frames are counted and skipped without losing the records after
them, the samples are the codec's, and KNS navigates on the GPS: within centimetres on the
synthetic log and within a few metres on the real one (whose 2.7 Hz IMU is too slow for
attitude: plumbing only).
"""
from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.codecs.mavlink import MavlinkEncoder
from drivers.logs import read_log
from drivers.logs.tlog import tlog_records
from drivers.counters import Counters
from drivers.samples import GnssFix, ImuSample
from kns_service.logreplay import ReplayOptions, load_fusion_config, replay_log
from kns_service.replay import ReplayResult, tlog_chunks
from tests.replay.outage_windows import tiled_outage_ends

LOGS = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "logs"
REAL_TLOG = LOGS / "arducopter-flight.tlog"
UNIX_T0_S = 1.7e9
LAT_DEG, LON_DEG, H_M, YAW_DEG = -35.3632621, 149.1652374, 584.0, -60.0


def _record(t_s: float, frame: bytes) -> bytes:
    return struct.pack(">Q", round((UNIX_T0_S + t_s) * 1e6)) + frame


@pytest.fixture(scope="module")
def synthetic_tlog(tmp_path_factory):
    rng = np.random.default_rng(7)
    enc = MavlinkEncoder(1, 1)
    out = bytearray()
    n_garbage = 0
    # a ground station's heartbeat first (not the vehicle's), then the quadrotor's
    out += _record(0.0, enc.pack(enc.mav.heartbeat_encode(
        mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)))
    out += _record(0.0, enc.pack(enc.mav.heartbeat_encode(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0)))
    for k in range(50 * 40):                               # 40 s at 50 Hz, at rest
        t = 0.02 * k
        s = ImuSample(t_device_s=t, t_rx_s=t, source="sim",
                      omega_b_radps=tuple(rng.normal(0.0, 1e-3, 3)),
                      f_b_mps2=tuple(np.array([0.0, 0.0, -9.79]) + rng.normal(0.0, 0.02, 3)))
        frame = bytearray(enc.encode(s))
        if k == 777:
            frame[-1] ^= 0xFF                              # broken CRC
        out += _record(t, bytes(frame))
        if k % 10 == 5:
            fix = GnssFix(t_device_s=t, t_rx_s=t, source="sim", lat_rad=math.radians(LAT_DEG),
                          lon_rad=math.radians(LON_DEG), h_m=H_M, h_msl_m=H_M,
                          v_ned_mps=(0.0, 0.0, 0.0), sigma_h_m=0.8, sigma_v_m=1.5,
                          sigma_vel_mps=0.2, fix_type=3, num_sats=12, ready=True, t_valid_s=t)
            out += _record(t, enc.encode(fix))
            gpi = enc.mav.global_position_int_encode(round(t * 1e3), round(LAT_DEG * 1e7),
                                                     round(LON_DEG * 1e7), round(H_M * 1e3),
                                                     0, 0, 0, 0, 65535)
            out += _record(t, enc.pack(gpi))
            att = enc.mav.attitude_encode(round(t * 1e3), 0.0, 0.0, math.radians(YAW_DEG),
                                          0.0, 0.0, 0.0)
            out += _record(t, enc.pack(att))
        if k % 499 == 100:
            out += b"\x00\x13garbage\xfe"                  # a stretch that is no record
            n_garbage += 1
    path = tmp_path_factory.mktemp("tlog") / "synthetic.tlog"
    path.write_bytes(bytes(out))
    return path, n_garbage


def test_records_resynchronise_after_garbage():
    enc = MavlinkEncoder(1, 1)
    hb = enc.pack(enc.mav.heartbeat_encode(18, 8, 0, 0, 4))
    buf = _record(0.0, hb) + b"\xfe\x09junk" + _record(0.1, hb) + _record(0.2, hb)
    c = Counters()
    recs = list(tlog_records(buf, c))
    assert [round(t - UNIX_T0_S, 3) for t, _, _ in recs] == [0.0, 0.1, 0.2]
    assert c.get("tlog/file", "garbage_bytes") == 6
    assert all(msgid == mavlink.MAVLINK_MSG_ID_HEARTBEAT for _, msgid, _ in recs)


def test_daemon_replay_splits_records_as_the_reader_does():
    enc = MavlinkEncoder(1, 1)
    hb = enc.pack(enc.mav.heartbeat_encode(18, 8, 0, 0, 4))
    buf = (_record(0.0, hb) + b"\xfe\x09junk" + _record(0.1, hb) + b"\x00\x13garbage\xfd"
           + _record(0.2, hb) + b"\x00\x01")                 # two stretches and a short tail
    res, c = ReplayResult(), Counters()
    chunks = list(tlog_chunks(buf, res))
    assert chunks == [(t, frame) for t, _, frame in tlog_records(buf, c)]
    assert [round(t - UNIX_T0_S, 3) for t, _ in chunks] == [0.0, 0.1, 0.2]
    assert res.corrupt_records == 2                             # a stretch once, not the tail
    assert res.skipped_bytes == 6 + 10 + 2 == c.get("tlog/file", "garbage_bytes")


def test_synthetic_tlog_reader(synthetic_tlog):
    path, n_garbage = synthetic_tlog
    log = read_log(path)
    assert log.format == "tlog" and log.timeline == "rx"
    assert log.counters.get("tlog/file", "garbage_bytes") == n_garbage * 10
    assert log.counters.get("tlog", "crc") == 1                  # counted by the codec
    assert log.imu_sources() == {"tlog/HIGHRES_IMU:0": 1999}      # all but the broken one
    assert log.gnss_sources() == {"tlog/GPS_INPUT:0": 200}
    assert set(log.reference) == {"gps", "autopilot_attitude", "autopilot_velocity",
                                  "autopilot_position"}
    yaw_deg = np.degrees(log.reference["autopilot_attitude"]["yaw_rad"][0])
    assert yaw_deg == pytest.approx(YAW_DEG, abs=1e-4)
    assert log.time_s(log.samples[0]) == pytest.approx(UNIX_T0_S, abs=1e-5)
    assert log.meta["vehicle"] == "multirotor"                    # the autopilot's heartbeat


def test_synthetic_tlog_replay(synthetic_tlog):
    path, _ = synthetic_tlog
    r = replay_log(read_log(path), load_fusion_config("consumer-mems"), ReplayOptions(settle_s=5.0))
    s = r.summary
    assert s["reached_end"]
    assert [(t["from"], t["to"]) for t in s["mode_transitions"]][:2] == [
        ("align", "inertial"), ("inertial", "gnss")]
    # the heading: the autopilot's yaw at the moment of alignment, said with its time
    (h,) = s["headings"]
    assert h["source"] == "autopilot" and h["t_s"] == s["aligned_at_s"]
    assert h["yaw_deg"] == pytest.approx(YAW_DEG, abs=1e-4)
    assert any(w.startswith("heading from autopilot at ") for w in s["warnings"])
    assert s["vs_gps"]["horizontal_m"]["max"] < 0.1
    assert s["vs_autopilot"]["roll_deg"]["max"] < 0.5
    assert s["vs_autopilot"]["yaw_deg"]["max"] < 1.0


@pytest.mark.skipif(not REAL_TLOG.exists(), reason="shared tlog not present")
def test_real_tlog_counts_corruption_and_replays():
    log = read_log(REAL_TLOG)
    c = log.counters
    assert c.get("tlog", "crc") > 1000                    # the corrupt chunks
    assert c.get("tlog", "garbage_bytes") > 0             # the codec resynchronising
    assert c.get("tlog/GPS_RAW_INT", "accepted") == 2710
    assert c.get("tlog/GPS_RAW_INT", "fix_too_low") == 148
    assert log.imu_sources() == {"tlog/RAW_IMU:0": 2856, "tlog/SCALED_IMU2": 2852}
    assert {k: v.source for k, v in log.reference.items()} == {
        "gps": "tlog/GPS_RAW_INT", "autopilot_attitude": "ATTITUDE",
        "autopilot_velocity": "GLOBAL_POSITION_INT", "autopilot_position": "GLOBAL_POSITION_INT"}
    assert log.meta["params"]["AHRS_TRIM_Y"] == pytest.approx(0.0336, abs=1e-4)
    assert log.meta["vehicle"] == "multirotor"
    # the first 400 s: GPS fix from ~75 s, the autopilot reboots at ~250 s
    r = replay_log(log, load_fusion_config("consumer-mems"), ReplayOptions(window_s=(0.0, 400.0)))
    s = r.summary
    assert s["reached_end"] and 2.0 < s["imu_rate_hz"] < 4.0
    assert s["imu_source"] == "tlog/SCALED_IMU2"          # calibrated before RAW_IMU
    assert s["fusion_counters"]["imu_gap"] > 0           # telemetry gaps and the reboot
    assert s["vs_gps"]["epochs_settled"] > 500
    assert s["vs_gps"]["horizontal_m"]["max"] < 5.0       # measured 1.3 m


def test_real_tlog_outages_held_by_the_drag():
    """30 s outages every 30 s (two runs of outages 60 s apart from 20 s after the first
    GNSS fusion, as benchmarks/real_logs_table.py). The copter is carried by hand at its
    first 3D fix (4 satellites, 64 s), 9 m above the heights of the next minutes, and KNS
    aligns in motion there. Taken as the ground, that height made the flight look "on the
    ground" to the drag model (353 drag updates over the log): 17 of 32 windows won,
    median 333 m. Aligned in motion, the ground is now unknown (aiding.ground)."""
    log = read_log(REAL_TLOG)
    cfg = load_fusion_config("consumer-mems")
    base = replay_log(log, cfg, ReplayOptions()).summary
    assert base["fusion_counters"]["drag"] > 1000
    first_s = next(t["t_s"] for t in base["mode_transitions"] if t["to"] == "gnss")
    kns, dr, sigma = tiled_outage_ends(log, cfg, first_s + 20.0, base["duration_s"])
    assert len(kns) >= 30
    # measured: 32 of 32 won, median 18 m against 360 m, error/sigma rms 0.91
    assert np.mean(kns < dr) >= 0.9, (kns, dr)
    assert np.median(kns) < 60.0
    assert 0.3 <= np.sqrt(np.mean((kns / sigma) ** 2)) <= 1.5, kns / sigma
