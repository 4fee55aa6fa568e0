"""PX4 ULog reader and replay, on a ULog file written here (no PX4 log ships in the shared
data): GIVEN a stationary vehicle with sensor_combined at 100 Hz (one NaN record), a GPS
at 5 Hz (first fixes without a 3D fix), the attitude, global and local position topics,
WHEN it is read and replayed, THEN the samples and references carry PX4's values in SI
units, the bad records are counted, and KNS aligns, fuses GNSS and sits on the GPS
position with the autopilot's attitude."""
from __future__ import annotations

import math
import struct

import numpy as np
import pytest

pytest.importorskip("pyulog")

from drivers.logs import read_log                                   # noqa: E402
from drivers.samples import GnssFix, ImuSample                      # noqa: E402
from kns_service.logreplay import ReplayOptions, load_fusion_config, replay_log  # noqa: E402

G_MPS2 = 9.80665
LAT_DEG, LON_DEG, ALT_MSL_M, UNDULATION_M = 47.397742, 8.545594, 488.0, 48.0
YAW_DEG, ROLL_DEG = 30.0, 2.0
_TYPES = {"uint64_t": "Q", "int32_t": "i", "uint32_t": "I", "float": "f", "double": "d",
          "uint8_t": "B", "bool": "?"}

TOPICS = {
    "sensor_combined": ["uint64_t timestamp", "float[3] gyro_rad", "uint32_t gyro_integral_dt",
                        "int32_t accelerometer_timestamp_relative",
                        "float[3] accelerometer_m_s2", "uint32_t accelerometer_integral_dt"],
    "vehicle_gps_position": ["uint64_t timestamp", "int32_t lat", "int32_t lon", "int32_t alt",
                             "int32_t alt_ellipsoid", "float s_variance_m_s", "float eph",
                             "float epv", "float vel_n_m_s", "float vel_e_m_s",
                             "float vel_d_m_s", "uint8_t fix_type", "bool vel_ned_valid",
                             "uint8_t satellites_used"],
    "vehicle_attitude": ["uint64_t timestamp", "float[4] q"],
    "vehicle_global_position": ["uint64_t timestamp", "double lat", "double lon", "float alt"],
    "vehicle_local_position": ["uint64_t timestamp", "float vx", "float vy", "float vz"],
}


def _pack_format(fields: list[str]) -> str:
    out = "<"
    for f in fields:
        tp, _ = f.split(" ")
        if "[" in tp:
            base, n = tp[:-1].split("[")
            out += _TYPES[base] * int(n)
        else:
            out += _TYPES[tp]
    return out


def _msg(kind: str, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), ord(kind)) + payload


def write_ulog(path, rows: dict[str, list[tuple]], int_params: dict[str, int] = {}) -> None:
    """A minimal ULog (format version 1): header, flag bits, int32 parameters, formats,
    subscriptions, data messages in time order."""
    out = bytearray(b"ULog\x01\x12\x35" + bytes([1]) + struct.pack("<Q", 0))
    out += _msg("B", bytes(16) + struct.pack("<3Q", 0, 0, 0))
    for name, value in int_params.items():
        key = f"int32_t {name}".encode()
        out += _msg("P", bytes([len(key)]) + key + struct.pack("<i", value))
    for name, fields in TOPICS.items():
        out += _msg("F", f"{name}:{';'.join(fields)};".encode())
    ids = {name: k for k, name in enumerate(TOPICS)}
    for name, k in ids.items():
        out += _msg("A", struct.pack("<BH", 0, k) + name.encode())
    items = sorted(((r[0], name, r) for name, rs in rows.items() for r in rs),
                   key=lambda x: (x[0], x[1]))
    for _, name, r in items:
        out += _msg("D", struct.pack("<H", ids[name]) + struct.pack(_pack_format(TOPICS[name]), *r))
    path.write_bytes(bytes(out))


@pytest.fixture(scope="module")
def ulog_path(tmp_path_factory):
    rng = np.random.default_rng(3)
    roll = math.radians(ROLL_DEG)
    f_b = np.array([0.0, -G_MPS2 * math.sin(roll), -G_MPS2 * math.cos(roll)])  # f = -g_b
    imu = []
    for k in range(4000):                                  # 40 s at 100 Hz
        t_us = 1_000_000 + 10_000 * k
        w = rng.normal(0.0, 2e-3, 3)
        f = f_b + rng.normal(0.0, 0.02, 3)
        if k == 2500:
            w = np.array([np.nan, 0.0, 0.0])               # a corrupt record
        imu.append((t_us, *w, 10_000, 0, *f, 10_000))
    gps = []
    for k in range(200):                                   # 40 s at 5 Hz
        t_us = 1_000_000 + 200_000 * k
        fix = 1 if k < 3 else 3
        gps.append((t_us, round(LAT_DEG * 1e7), round(LON_DEG * 1e7), round(ALT_MSL_M * 1e3),
                    round((ALT_MSL_M + UNDULATION_M) * 1e3), 0.2, 0.8, 1.2, 0.0, 0.0, 0.0,
                    fix, True, 12))
    half = math.radians(YAW_DEG) / 2.0
    hr = roll / 2.0
    q = (math.cos(hr) * math.cos(half), math.sin(hr) * math.cos(half),
         math.sin(hr) * math.sin(half), math.cos(hr) * math.sin(half))   # q_yaw * q_roll
    att = [(1_000_000 + 100_000 * k, *q) for k in range(400)]
    glob = [(1_000_000 + 100_000 * k, LAT_DEG, LON_DEG, ALT_MSL_M) for k in range(400)]
    loc = [(1_000_000 + 100_000 * k, 0.0, 0.0, 0.0) for k in range(400)]
    path = tmp_path_factory.mktemp("ulog") / "synthetic.ulg"
    write_ulog(path, {"sensor_combined": imu, "vehicle_gps_position": gps,
                      "vehicle_attitude": att, "vehicle_global_position": glob,
                      "vehicle_local_position": loc}, {"MAV_TYPE": 13})    # hexarotor
    return path


def test_ulog_reader_maps_px4_topics(ulog_path):
    log = read_log(ulog_path)
    assert log.format == "ulog" and log.timeline == "device"
    imu = [s for s in log.samples if isinstance(s, ImuSample)]
    assert len(imu) == 3999 and imu[0].source == "ulog/sensor_combined:0"
    assert imu[0].t_device_s == pytest.approx(1.0) and imu[1].dt_s == pytest.approx(0.01)
    assert log.counters.get("ulog/sensor_combined:0", "non_finite") == 1
    fixes = [s for s in log.samples if isinstance(s, GnssFix)]
    assert len(fixes) == 197                                # fix type 1 rejected
    assert log.counters.get("ulog/vehicle_gps_position:0", "fix_too_low") == 3
    f = fixes[0]
    assert f.h_m == pytest.approx(ALT_MSL_M + UNDULATION_M)  # PX4's ellipsoid height
    assert f.h_msl_m == pytest.approx(ALT_MSL_M)
    assert math.degrees(f.lat_rad) == pytest.approx(LAT_DEG, abs=1e-7)
    assert f.sigma_h_m == pytest.approx(0.8 / math.sqrt(2.0), rel=1e-6)
    att = log.reference["autopilot_attitude"]
    assert np.degrees(att["yaw_rad"][0]) == pytest.approx(YAW_DEG, abs=1e-4)
    assert np.degrees(att["roll_rad"][0]) == pytest.approx(ROLL_DEG, abs=1e-4)
    assert set(log.reference) == {"gps", "autopilot_attitude", "autopilot_position",
                                  "autopilot_velocity"}
    assert log.meta["params"]["MAV_TYPE"] == 13 and log.meta["vehicle"] == "multirotor"


def test_ulog_replay_aligns_and_sits_on_gps(ulog_path):
    log = read_log(ulog_path)
    r = replay_log(log, load_fusion_config("consumer-mems"), ReplayOptions(settle_s=5.0))
    s = r.summary
    assert s["reached_end"] and s["imu_rate_hz"] == pytest.approx(100.0, rel=1e-3)
    assert [(t["from"], t["to"]) for t in s["mode_transitions"]][:2] == [
        ("align", "inertial"), ("inertial", "gnss")]
    # the heading: the autopilot's yaw at the moment of alignment, said with its time
    (h,) = s["headings"]
    assert h["source"] == "autopilot" and h["t_s"] == s["aligned_at_s"]
    assert h["yaw_deg"] == pytest.approx(YAW_DEG, abs=1e-3)
    assert any(w.startswith("heading from autopilot at ") for w in s["warnings"])
    assert s["vs_gps"]["horizontal_m"]["max"] < 0.5
    assert s["vs_autopilot"]["roll_deg"]["max"] < 0.5
    assert s["vs_autopilot"]["yaw_deg"]["max"] < 1.0
