"""The daemon with three devices on three clocks (the emulator's kns-frames mode).

GIVEN `kns run` with a KNS IMU, a KNS RVS and a u-blox GNSS on three UDP ports (three clock
domains: IMU device time = t + 1000 s, RVS = t + 5 s running 100 ppm fast, GNSS time of
week = 302400 s + t) and a MAVLink FC link for the outputs, and an 80 s flight sent 5x
accelerated, the FC side answering TIMESYNC,
WHEN it has been played,
THEN every clock's rate is estimated (1/5, the same for all relative to the IMU's), the RVS and GNSS samples reach the fusion
core on the IMU's timeline (none late), the GNSS mode is reached and the position is
within bounds of truth at the ODOMETRY time stamps (the IMU's device time).
"""
from __future__ import annotations

import json
import select
import socket
import time
from dataclasses import replace

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from test_daemon_support import (DaemonProcess, decode, free_udp_port, last_odometry_time_s,
                                 receive_until, short_flight, truth_ned)

SPEEDUP = 5.0                      # the fusion core needs ~0.35 s of CPU per second at 10x;
                                   # x5 leaves room for a loaded CI machine (it once lost GNSS at x8)
DURATION_S = 80.0
IMU_OFFSET_S, RVS_OFFSET_S, GNSS_TOW0_S = 1000.0, 5.0, 302400.0
RVS_DRIFT = 1e-4


def _frames(sim):
    """(t_s, port key, bytes) of every device frame, in time order."""
    from drivers.codecs.kns_frames import KnsEncoder
    from drivers.codecs.ubx import encode_nav_pvt
    from drivers.samples import DopplerVelocity, GnssFix, ImuSample, RadarAltitude

    enc = KnsEncoder()
    out, height = [], None
    for t, s in sim.samples():
        if t > DURATION_S:
            break
        if isinstance(s, ImuSample):
            out.append((t, "imu", enc.encode_imu(replace(s, t_device_s=t + IMU_OFFSET_S))))
        elif isinstance(s, RadarAltitude):
            height = s
        elif isinstance(s, DopplerVelocity):
            t_dev = RVS_OFFSET_S + t * (1.0 + RVS_DRIFT)
            out.append((t, "rvs", enc.encode_rvs(replace(height, t_device_s=t_dev), s)))
        elif isinstance(s, GnssFix):
            out.append((t, "gnss", encode_nav_pvt(replace(s, t_valid_s=GNSS_TOW0_S + t))))
    return out


def _config(ports) -> str:
    return f"""
[[input]]
name = "fc"
url = "udp:127.0.0.1:{ports['fc']}"
fc = true
kinds = []

[[input]]
name = "imu"
url = "udp:127.0.0.1:{ports['imu']}"
protocol = "kns-frames"
kinds = ["imu"]

[[input]]
name = "rvs"
url = "udp:127.0.0.1:{ports['rvs']}"
protocol = "kns-frames"
kinds = ["radar", "doppler"]

[[input]]
name = "gnss"
url = "udp:127.0.0.1:{ports['gnss']}"
protocol = "ubx"

[timing]
timesync_period_s = 0.2

[fusion.filter.doppler]
latency_s = 0.4                    # the simulated RVS's (SPEC 1.3), not the 0.3 s default

[output]
time_base = "fusion"
odometry_frame = "LOCAL_NED"
estimator_type = "VISION"

[health]
log_period_s = 1.0
"""


def _answer_timesync(fc_sock, mav, got):
    """Answer the daemon's TIMESYNC requests with our monotonic clock, like an autopilot."""
    for _, data in got[_answer_timesync.seen:]:
        for m in mav.parse_buffer(data) or []:
            if m.get_type() == "TIMESYNC" and m.tc1 == 0:
                reply = mavlink.MAVLink(None, 1, 1).timesync_encode(time.monotonic_ns(), m.ts1)
                fc_sock.send(reply.pack(mavlink.MAVLink(None, 1, 1)))
    _answer_timesync.seen = len(got)


def test_three_clock_domains_over_loopback(tmp_path):
    sim = short_flight(duration_s=DURATION_S, gnss_lost_s=None, seed=4, hold_s=35.0)
    frames = _frames(sim)
    ports = {k: free_udp_port() for k in ("fc", "imu", "rvs", "gnss")}
    socks = {}
    for k, p in ports.items():
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.connect(("127.0.0.1", p))
        s.setblocking(False)
        socks[k] = s
    fc = socks["fc"]
    hb = mavlink.MAVLink(None, 1, 1)
    heartbeat = hb.heartbeat_encode(2, 3, 0, 0, 4).pack(hb)
    daemon = DaemonProcess(_config(ports), tmp_path)
    got, mav = [], mavlink.MAVLink(None)
    _answer_timesync.seen = 0
    try:
        daemon.wait_ready()
        fc.send(heartbeat)                                 # the daemon answers the last sender
        t0 = time.monotonic()
        next_hb = t0
        for t_s, key, data in frames:
            while (wait := t0 + t_s / SPEEDUP - time.monotonic()) > 0:
                if select.select([fc], [], [], min(wait, 0.005))[0]:
                    _drain(fc, got)
                    _answer_timesync(fc, mav, got)
                daemon.notify.poll()
            socks[key].send(data)
            if time.monotonic() > next_hb:
                fc.send(heartbeat)
                next_hb += 1.0
        receive_until(fc, got, lambda g: last_odometry_time_s(g) > IMU_OFFSET_S + DURATION_S - 1.0,
                      20.0, on_idle=daemon.notify.poll)
        rc = daemon.terminate()
    finally:
        daemon.kill()
        for s in socks.values():
            s.close()
    assert rc == 0, daemon.log.read_text()
    stats = json.loads(daemon.stats.read_text())

    assert stats["primary_imu"] == "imu/KNS_IMU"
    # receive times are stamped by the daemon's event loop: on a loaded machine it lags and
    # every clock looks slower alike; the rates relative to the IMU's must still be right
    clocks = stats["clocks"]
    imu_rate = clocks["imu"]["rate"]
    assert 1.0 / SPEEDUP * 0.98 < imu_rate < 1.0 / SPEEDUP * 3.0, clocks
    assert clocks["gnss"]["rate"] / imu_rate == pytest.approx(1.0, abs=5e-3), clocks
    assert clocks["rvs"]["rate"] / imu_rate == pytest.approx(1.0 / (1.0 + RVS_DRIFT), abs=5e-3), clocks
    assert stats["aligner"]["late_dropped"] == 0 and stats["aligner"]["no_timeline"] < 5
    assert stats["core"]["rvs"] > 1000 and stats["core"]["gnss"] > 60
    assert stats["timesync"]["fc"]["replies"] > 3
    modes = [(old, new) for _, old, new, _ in stats["modes"]]
    assert modes[:2] == [("align", "inertial"), ("inertial", "gnss")], modes
    assert all(old != "gnss" for old, _ in modes[2:]), f"GNSS lost: {stats['modes']}"

    odo = [m for _, m in decode(got) if m.get_type() == "ODOMETRY"]
    assert odo and all(m.frame_id == mavlink.MAV_FRAME_LOCAL_NED for m in odo)
    assert all(m.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_VISION for m in odo)
    t = np.array([m.time_usec for m in odo]) / 1e6 - IMU_OFFSET_S
    st = sim.traj.state_at(np.array([0.0]))
    # origin: the first valid position (the first GNSS fix); compare through lat/lon instead
    gp = [m for _, m in decode(got) if m.get_type() == "GLOBAL_POSITION_INT"]
    tg = np.array([m.time_boot_ms for m in gp]) / 1e3 - IMU_OFFSET_S
    keep = tg > 50.0
    origin = (float(st.lat_rad[0]), float(st.lon_rad[0]), float(st.h_m[0]))
    from kns_service.nav import earth
    p = earth.ned_offset_m(np.radians([m.lat * 1e-7 for m in gp]), np.radians([m.lon * 1e-7 for m in gp]),
                           np.array([m.alt / 1e3 for m in gp]), *origin)[keep]
    p_true, _, _, _ = truth_ned(sim, tg[keep], origin)
    eh = np.hypot(*(p - p_true)[:, :2].T)
    assert keep.sum() > 10 and eh.max() < 8.0, f"horizontal error {eh.max():.1f} m"
    assert t.max() > DURATION_S - 1.0


def _drain(sock, got):
    while True:
        try:
            got.append((time.monotonic(), sock.recv(65536)))
        except BlockingIOError:
            return
