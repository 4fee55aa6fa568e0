"""The daemon end to end over real loopback UDP.

GIVEN `kns run` in a subprocess (its FC link on an ephemeral UDP port, a real unix datagram
socket as NOTIFY_SOCKET, the recorder on) and a 140 s simulated flight (40 s at rest, then
climb and turns; GNSS until 105 s, radar altimeter + Doppler throughout) encoded with the
drivers' MavlinkEncoder and sent 16x accelerated (about 9 s),
WHEN the flight has been played and the daemon gets SIGTERM,
THEN every output decoded with pymavlink is as specified (frames, covariance, reset
counter, quality, HEARTBEAT, STATUSTEXT), the solution is within the stated bounds of
truth, systemd saw READY/WATCHDOG/STATUS/STOPPING, the daemon exited 0 with its recording
flushed, and replaying the recording reproduces every solution bit for bit.

One flight serves all the checks (it is the expensive part); each check is a helper with
its own message.
"""
from __future__ import annotations

import json
import math
import socket
from collections import Counter

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from test_daemon_support import (DaemonProcess, decode, free_udp_port, last_odometry_time_s,
                                 receive_until, send_paced, short_flight, truth_ned)

SPEEDUP = 16.0
DURATION_S = 140.0
GNSS_LOST_S = 105.0
# Accuracy bounds (truth vs ODOMETRY, fusion timeline): GNSS-aided after convergence the
# bench reaches ~1-3 m horizontal; the GNSS altitude carries its systematic error
# (12 m 2-sigma); after GNSS loss 35 s of RVS/inertial flight add a few metres.
MAX_H_ERR_GNSS_M = 8.0
MAX_H_ERR_AFTER_LOSS_M = 25.0
MAX_V_ERR_M = 20.0
MAX_VEL_ERR_GNSS_MPS = 0.5


def _config(port: int, origin, rec_dir) -> str:
    lat, lon, h = origin
    return f"""
[[input]]
name = "fc"
url = "udp:127.0.0.1:{port}"
protocol = "mavlink"
fc = true
mavlink.allowed_systems = [1]

[fusion]
imu_rate_hz = 100.0

[timing]
reorder_window_s = 0.01

[output]
time_base = "fusion"
odometry_rate_hz = 50.0
odometry_frame = "LOCAL_FRD"
estimator_type = "VIO"
origin = [{math.degrees(lat)!r}, {math.degrees(lon)!r}, {h!r}]
global_position_rate_hz = 10.0
gps_input_rate_hz = 5.0
estimator_status_rate_hz = 2.0

[health]
log_period_s = 2.0
status_period_s = 0.5

[recorder]
enabled = true
path = "{rec_dir}"
flush_period_s = 0.5
"""


@pytest.fixture(scope="module")
def flight():
    sim = short_flight(duration_s=DURATION_S, gnss_lost_s=GNSS_LOST_S)
    from drivers.codecs.mavlink import MavlinkEncoder
    enc = MavlinkEncoder(1, 1)
    frames = [(t, enc.encode(s)) for t, s in sim.samples() if t <= DURATION_S]
    return sim, frames


def test_daemon_flight_over_loopback(flight, tmp_path):
    sim, frames = flight
    st0 = sim.traj.state_at(np.array([0.0]))
    origin = (float(st0.lat_rad[0]), float(st0.lon_rad[0]), float(st0.h_m[0]))
    port = free_udp_port()
    rec_dir = tmp_path / "rec"
    daemon = DaemonProcess(_config(port, origin, rec_dir), tmp_path)
    try:
        daemon.wait_ready()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        got, _ = send_paced(frames, ("127.0.0.1", port), SPEEDUP, sock, on_idle=daemon.notify.poll)
        # on a loaded machine the daemon may lag: let it catch up before stopping it
        caught_up = receive_until(sock, got, lambda g: last_odometry_time_s(g) > DURATION_S - 1.0,
                                  30.0, on_idle=daemon.notify.poll)
        sock.close()
        rc = daemon.terminate()
    finally:
        daemon.kill()
    log_text = daemon.log.read_text()
    assert caught_up, "the daemon did not process the whole flight within 30 s"
    assert rc == 0, log_text
    stats = json.loads(daemon.stats.read_text())
    msgs = decode(got)
    kinds = Counter(m.get_type() for _, m in msgs)
    assert kinds["ODOMETRY"] > 250, (kinds, log_text[-3000:])

    _check_shutdown_and_notify(daemon, log_text)
    _check_heartbeat(msgs, stats)
    odo = [m for _, m in msgs if m.get_type() == "ODOMETRY"]
    _check_odometry_rate([t for t, m in msgs if m.get_type() == "ODOMETRY"])
    _check_odometry_fields(odo)
    _check_covariances(odo)
    _check_reset_counter(odo)
    _check_quality_falls(odo)
    _check_statustext(msgs, stats)
    _check_accuracy(odo, msgs, sim, origin)
    _check_other_streams(msgs)
    _check_no_losses(stats, len(frames))
    _check_replay_bit_identical(rec_dir, stats)


def _check_shutdown_and_notify(daemon, log_text):
    notes = daemon.notify.messages
    assert any(n.startswith("READY=1") for n in notes), notes[:5]
    assert sum(n == "WATCHDOG=1" for n in notes) >= 5, "too few WATCHDOG=1 pings"
    statuses = [n for n in notes if n.startswith("STATUS=mode=")]
    assert any("mode=gnss" in s and "| sources " in s and "fc/HIGHRES_IMU:0=" in s
               for s in statuses), statuses[-5:]
    assert any(n.startswith("STOPPING=1") for n in notes), notes[-5:]
    assert "shutting down: received SIGTERM" in log_text
    assert "recorder flushed and closed" in log_text


def _check_heartbeat(msgs, stats):
    hb = [(t, m) for t, m in msgs if m.get_type() == "HEARTBEAT"]
    assert hb, "no HEARTBEAT"
    for _, m in hb:
        assert m.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
        assert m.autopilot == mavlink.MAV_AUTOPILOT_INVALID
        assert m.get_srcComponent() == mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
        assert m.get_srcSystem() == 1
    span = hb[-1][0] - hb[0][0]
    rate = (len(hb) - 1) / span
    assert 0.7 < rate < 1.4, f"HEARTBEAT at {rate:.2f} Hz"
    assert hb[-1][1].system_status == mavlink.MAV_STATE_ACTIVE


def _check_odometry_rate(t_recv):
    # 50 Hz of the monotonic clock (scheduled on the IMU arrivals)
    dt = float(np.median(np.diff(t_recv)))
    assert 0.012 < dt < 0.035, f"ODOMETRY every {dt * 1e3:.1f} ms"


def _check_odometry_fields(odo):
    for m in odo:
        assert m.frame_id == mavlink.MAV_FRAME_LOCAL_FRD
        assert m.child_frame_id == mavlink.MAV_FRAME_BODY_FRD
        assert m.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_VIO
        assert m.get_srcComponent() == 191
        assert abs(np.linalg.norm(m.q) - 1.0) < 1e-6
        assert 0 <= m.quality <= 100
    t = np.array([m.time_usec for m in odo])
    assert (np.diff(t) > 0).all(), "ODOMETRY time_usec not increasing"


def _check_covariances(odo):
    from kns_service.mavlink_out import from_upper_triangle
    for m in odo:
        for name, cov in (("pose", m.pose_covariance), ("velocity", m.velocity_covariance)):
            P = from_upper_triangle(cov)
            assert np.isfinite(P).all(), f"{name} covariance unknown in {m}"
            assert np.allclose(P, P.T)
            assert np.linalg.eigvalsh(P).min() > 0.0, f"{name} covariance not positive definite"


def _check_reset_counter(odo):
    rc = np.array([m.reset_counter for m in odo])
    assert (np.diff(rc) >= 0).all(), "reset_counter went back"
    # GNSS acquisition, then the heading aligned from GNSS velocity once moving: a reset
    # inside the stream
    assert rc[-1] > rc[0], f"reset_counter {rc[0]} .. {rc[-1]}"
    # every discontinuity (a jump in yaw or position) comes with a bump
    pos = np.array([[m.x, m.y, m.z] for m in odo])
    q = np.array([m.q for m in odo])
    yaw = np.arctan2(2 * (q[:, 0] * q[:, 3] + q[:, 1] * q[:, 2]), 1 - 2 * (q[:, 2] ** 2 + q[:, 3] ** 2))
    dyaw = np.abs((np.diff(yaw) + np.pi) % (2 * np.pi) - np.pi)
    speed = np.array([math.hypot(m.vx, m.vy) for m in odo])
    t = np.array([m.time_usec for m in odo]) / 1e6
    jump = np.linalg.norm(np.diff(pos, axis=0), axis=1) - speed[1:] * np.diff(t)
    for k in np.flatnonzero((dyaw > np.radians(10.0)) | (jump > 20.0)):
        assert rc[k + 1] != rc[k], f"discontinuity at t={t[k + 1]:.1f} s without a reset_counter bump"


def _check_quality_falls(odo):
    t = np.array([m.time_usec for m in odo]) / 1e6
    q = np.array([m.quality for m in odo])
    before = q[(t > GNSS_LOST_S - 20) & (t < GNSS_LOST_S)]
    after = q[t > DURATION_S - 5]
    assert before.size and after.size
    # medians: a late output's quality also falls with its age (a loaded machine)
    assert np.median(after) < np.median(before), \
        f"quality {np.median(before)} with GNSS, {np.median(after)} without (medians)"


def _check_statustext(msgs, stats):
    texts = [m.text for _, m in msgs if m.get_type() == "STATUSTEXT"]
    modes = [(old, new) for _, old, new, _ in stats["modes"]]
    assert modes[0] == ("align", "inertial")
    assert ("inertial", "gnss") in modes
    assert any(old == "gnss" for old, _ in modes), f"GNSS loss not seen in {modes}"
    for old, new in modes:
        assert any(t.startswith(f"KNS {old}->{new}") for t in texts), (old, new, texts)


def _check_accuracy(odo, msgs, sim, origin):
    t = np.array([m.time_usec for m in odo]) / 1e6         # fusion timeline = simulated time
    pos = np.array([[m.x, m.y, m.z] for m in odo])        # LOCAL_FRD with heading 0 = NED
    v_b = np.array([[m.vx, m.vy, m.vz] for m in odo])
    p_true, _, vb_true, _ = truth_ned(sim, t, origin)
    err = pos - p_true
    eh = np.hypot(err[:, 0], err[:, 1])
    gnss = (t > 60.0) & (t < GNSS_LOST_S)
    after = t >= GNSS_LOST_S
    assert eh[gnss].max() < MAX_H_ERR_GNSS_M, f"horizontal error {eh[gnss].max():.1f} m with GNSS"
    assert eh[after].max() < MAX_H_ERR_AFTER_LOSS_M, f"horizontal error {eh[after].max():.1f} m after loss"
    assert np.abs(err[t > 60.0, 2]).max() < MAX_V_ERR_M
    ev = np.linalg.norm(v_b - vb_true, axis=1)
    print(f"accuracy: horizontal max {eh[gnss].max():.2f} m with GNSS, {eh[after].max():.2f} m "
          f"after loss; vertical max {np.abs(err[t > 60.0, 2]).max():.2f} m; body velocity max "
          f"{ev[gnss].max():.3f} m/s with GNSS")           # shown with -s or on failure
    assert ev[gnss].max() < MAX_VEL_ERR_GNSS_MPS, f"body velocity error {ev[gnss].max():.2f} m/s"
    # GLOBAL_POSITION_INT agrees with ODOMETRY's local frame
    from kns_service.nav import earth
    gp = [m for _, m in msgs if m.get_type() == "GLOBAL_POSITION_INT" and m.time_boot_ms / 1e3 > 60]
    tg = np.array([m.time_boot_ms for m in gp]) / 1e3
    lat = np.radians([m.lat * 1e-7 for m in gp])
    lon = np.radians([m.lon * 1e-7 for m in gp])
    p_gp = earth.ned_offset_m(lat, lon, np.array([m.alt / 1e3 for m in gp]), *origin)
    p_true_g, _, _, _ = truth_ned(sim, tg, origin)
    assert np.hypot(*(p_gp - p_true_g)[:, :2].T).max() < MAX_H_ERR_AFTER_LOSS_M


def _check_other_streams(msgs):
    gps = [m for _, m in msgs if m.get_type() == "GPS_INPUT"]
    assert gps and all(m.fix_type == 3 and m.get_srcComponent() == 191 for m in gps)
    assert all(m.horiz_accuracy > 0 for m in gps)
    est = [m for _, m in msgs if m.get_type() == "ESTIMATOR_STATUS"]
    assert est and est[-1].flags & mavlink.ESTIMATOR_ATTITUDE
    ts = [m for _, m in msgs if m.get_type() == "TIMESYNC"]
    assert ts and all(m.tc1 == 0 for m in ts)              # our requests


def _check_no_losses(stats, n_frames):
    tr = stats["transports"]["fc"]
    assert tr["rx_dropped"] == 0
    assert stats["aligner"]["late_dropped"] == 0
    c = stats["codecs"]
    assert c.get("fc", {}).get("lost_frames", 0) == 0 and c.get("fc", {}).get("crc", 0) == 0
    accepted = sum(v.get("accepted", 0) for k, v in c.items() if k != "fc")
    assert accepted == stats["pipeline"]["chunks"], "a received frame did not become a sample"
    assert accepted > n_frames - 200           # all but the last second's, cut by SIGTERM


def _check_replay_bit_identical(rec_dir, stats):
    from kns_service.replay import replay_session
    files = sorted(rec_dir.glob("*.knsrec"))
    assert files, "no recording"
    res = replay_session(files[0])
    assert not res.truncated and res.corrupt_records == 0
    assert len(res.recorded) == stats["pipeline"]["output_instants"] > 250
    assert res.identical, f"replayed solution differs from the live one at {res.first_difference()}"
    assert res.stats["core"] == stats["core"]


def test_daemon_exits_1_naming_an_input_it_cannot_open(tmp_path):
    import subprocess
    import sys
    from test_daemon_support import ROOT
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        cfg = tmp_path / "kns.toml"
        cfg.write_text(f'[[input]]\nname = "fc"\nurl = "udp:127.0.0.1:{port}"\nfc = true\n')
        res = subprocess.run([sys.executable, "-m", "kns_service.cli", "run", "--config", str(cfg)],
                             cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert res.returncode == 1
    assert f"input fc: cannot open udp:127.0.0.1:{port}" in res.stderr
