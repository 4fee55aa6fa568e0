"""`.tlog` files through the replay path (the daemon's own pipeline).

GIVEN a tlog written with pymavlink (`mavutil.mavlink_connection(path, write=True)`) from a
simulated flight, with garbage stretches between records and a frame with a broken CRC,
WHEN it is replayed,
THEN the corrupt stretches are counted and skipped, the good frames decode (pymavlink's own
reader reads the file too), the flight aligns and navigates, and a second replay gives the
same solutions. The dronekit ArduCopter tlog (telemetry rates, corrupt chunks) goes through
the same path without crashing.
"""
from __future__ import annotations

import struct
from pathlib import Path

import pytest
from pymavlink import mavutil

from kns_service.config import parse_config_text
from kns_service.replay import replay_session, solutions_identical
from test_daemon_support import short_flight

SHARED_TLOG = Path(__file__).resolve().parents[3] / "shared" / "data" / "logs" / "arducopter-flight.tlog"
CONFIG = parse_config_text("""
[[input]]
name = "fc"
url = "udp:127.0.0.1:14550"
fc = true
""")
UNIX_T0_S = 1.7e9


@pytest.fixture(scope="module")
def tlog(tmp_path_factory):
    from drivers.codecs.mavlink import MavlinkEncoder
    sim = short_flight(duration_s=60.0, gnss_lost_s=None, hold_s=35.0)
    enc = MavlinkEncoder(1, 1)
    path = tmp_path_factory.mktemp("tlog") / "flight.tlog"
    path.touch()                                      # mavutil opens existing files as logs
    out = mavutil.mavlink_connection(str(path), write=True)
    garbage = 0
    for k, (t, s) in enumerate(sim.samples()):
        if t > 60.0:
            break
        frame = bytearray(enc.encode(s))
        if k == 1000:
            frame[-1] ^= 0xFF                         # a broken CRC inside a record
        out.write(struct.pack(">Q", int((UNIX_T0_S + t) * 1e6)) + bytes(frame))
        if k % 997 == 500:
            out.write(b"\x00\x13garbage\xfd")         # a stretch that is no record
            garbage += 1
    out.close()
    return path, garbage


def test_pymavlink_tlog_replays_through_the_pipeline(tlog):
    path, garbage = tlog
    reader = mavutil.mavlink_connection(str(path))
    n_imu = 0
    while (m := reader.recv_match(type="HIGHRES_IMU")) is not None:
        n_imu += 1
    assert n_imu > 5500                                # a genuine tlog

    res = replay_session(path, CONFIG)
    assert res.corrupt_records == garbage and res.skipped_bytes == 10 * garbage
    codecs = res.stats["codecs"]
    assert codecs["fc"]["crc"] == 1
    assert codecs["fc/HIGHRES_IMU:0"]["accepted"] >= n_imu - 1
    modes = [(old, new) for _, old, new, _ in res.stats["modes"]]
    assert modes[:2] == [("align", "inertial"), ("inertial", "gnss")]
    assert len(res.solutions) > 100 and res.solutions[-1].valid
    again = replay_session(path, CONFIG)
    assert len(again.solutions) == len(res.solutions)
    assert all(solutions_identical(a, b) for a, b in zip(res.solutions, again.solutions))


@pytest.mark.skipif(not SHARED_TLOG.exists(), reason="shared dronekit tlog not present")
def test_dronekit_tlog_goes_through_without_crashing():
    res = replay_session(SHARED_TLOG, CONFIG)
    codecs = res.stats["codecs"]
    assert res.chunks > 50000
    assert res.corrupt_records >= 1 and codecs["fc"]["crc"] > 0      # counted, not fatal
    assert codecs["fc/GPS_RAW_INT"]["accepted"] > 1000
    assert res.stats["primary_imu"] in ("fc/RAW_IMU:0", "fc/SCALED_IMU2")
