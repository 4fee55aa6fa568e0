"""The daemon on a multirotor with the rotor-drag model, over real loopback UDP.

GIVEN `kns run` with `[fusion.filter.drag] enabled = true` and its FC link on an
ephemeral UDP port. A simulated multirotor (sim_link.multirotor: 15 s at rest, then a
climb, legs of 5-7 m/s and turns of the nose, in a 3.6 m/s wind) sends HIGHRES_IMU at
50 Hz from a MEMS IMU that vibrates, and GPS_INPUT at 5 Hz. GNSS is lost from 85 s to
the end at 115 s. The flight is encoded with the drivers' MavlinkEncoder and sent 8x
accelerated,
WHEN the flight has been played,
THEN the daemon fused the drag model while airborne. Its log says the inertial mode is
rotor-drag aided. GLOBAL_POSITION_INT stays within a few metres of truth with GNSS, and
within 20 m at the end of the 30 s outage (free inertial flight drifts about 30 m on
average on this flight, and up to 64 m: tests/scenario/test_drag_sim.py).
"""
from __future__ import annotations

import dataclasses
import json
import socket
from dataclasses import replace

import numpy as np
from kns_service.nav.earth import position_error_ned_m
from kns_service.nav.filter import FilterConfig
from sim_link.loopback_flight import to_toml
from sim_link.multirotor import MultirotorTrajectory
from sim_link.scenario import Outage, load_scenario
from sim_link.sensors.gnss import GnssErrorConfig
from sim_link.sensors.imu import ImuErrorConfig
from sim_link.stream import SimulatedFlight
from test_daemon_support import (DaemonProcess, decode, free_udp_port, receive_until,
                                 send_paced)

SPEEDUP = 8.0
RATE_HZ = 50.0
HOLD_S, DURATION_S = 15.0, 115.0
OUTAGE = (85.0, 30.0)
VIBRATION_MPS2 = 0.3                    # 1 sigma of the 0.2 s mean of f_x, f_y
IMU = ImuErrorConfig(gyro_bias_dph=20.0, gyro_drift_sigma_dph=2.0, gyro_scale_ppm=500.0,
                     gyro_misalign_arcsec=100.0, gyro_arw_dpsh=0.2, accel_bias_mg=3.0,
                     accel_drift_sigma_mg=0.3, accel_scale_ppm=500.0,
                     accel_misalign_arcsec=100.0, accel_vrw_mps_per_sqrth=0.1)


def _flight():
    """The multirotor truth, its sensors (paper-rvs's scenario with a MEMS IMU and a 5 Hz
    GNSS lost at 85 s) and the MAVLink frames, vibration added to the accelerometer."""
    h = HOLD_S
    traj = MultirotorTrajectory(
        lat_deg=55.7, lon_deg=37.6, h_m=150.0, heading_deg=30.0, duration_s=DURATION_S + 1.0,
        mu_per_s=(0.25, 0.2), wind_ne_mps=(2.0, -3.0),
        velocity_ramps=[(h, 4, 5, 0, -1), (h + 6, 3, 0, 0, 1), (h + 15, 5, -5, 6, 0),
                        (h + 30, 5, 3, -6, 0), (h + 45, 5, -3, 0, 0.5), (h + 52, 4, 0, 0, -0.5),
                        (h + 65, 5, 4, 4, 0), (h + 78, 5, -4, -2, 0)],
        yaw_rate_ramps=[(h + 10, 2, 20), (h + 20, 2, -20), (h + 35, 3, -30), (h + 42, 3, 30),
                        (h + 70, 2, 15), (h + 80, 2, -15)])
    scn = load_scenario("paper-rvs")
    scn = replace(scn, imu=IMU, gnss=GnssErrorConfig(rate_hz=5.0, vel_latency_s=0.2),
                  timeline=replace(scn.timeline, imu_rate_hz=RATE_HZ, gnss_on_s=0.0,
                                   gnss_lost_s=None, gnss_outage=(Outage(*OUTAGE),)))
    sim = SimulatedFlight(scn, seed=5, rvs=False, traj=traj)
    from drivers.codecs.mavlink import MavlinkEncoder
    from drivers.samples import ImuSample
    enc, rng = MavlinkEncoder(1, 1), np.random.default_rng(5)
    step = VIBRATION_MPS2 * np.sqrt(0.2) / np.sqrt(RATE_HZ)        # per sample, m/s
    frames = []
    for t, s in sim.samples():
        if t > DURATION_S:
            break
        if isinstance(s, ImuSample):
            dv = np.array(s.dv_b_mps)
            dv[:2] += step * rng.standard_normal(2)
            s = replace(s, dv_b_mps=tuple(dv))
        frames.append((t, enc.encode(s)))
    return sim, frames


def _config(port: int, heading_deg: float) -> str:
    model = IMU.datasheet_belief(FilterConfig().model)
    vibration_vrw = VIBRATION_MPS2 * np.sqrt(0.2)
    model = replace(model, vrw_mps_per_sqrt_s=float(np.hypot(model.vrw_mps_per_sqrt_s,
                                                              vibration_vrw)))
    fusion = {"imu_rate_hz": RATE_HZ,
              "alignment": {"static_s": 10.0, "heading_source": "config",
                            "heading_deg": heading_deg, "heading_sigma_deg": 2.0,
                            "max_rate_dps": 5.0, "max_accel_dev_mps2": 1.0},
              "filter": {"gnss_vel_latency_s": 0.2,
                         "drag": {"enabled": True, "sigma_mps2": VIBRATION_MPS2,
                                  "wind_psd_m2ps3": 1e-4},
                         "model": {k: v for k, v in dataclasses.asdict(model).items()
                                   if v is not None}}}
    return to_toml({
        "input": [{"name": "fc", "url": f"udp:127.0.0.1:{port}", "protocol": "mavlink",
                   "fc": True, "mavlink": {"allowed_systems": [1]}}],
        "timing": {"reorder_window_s": 0.01},
        # GLOBAL_POSITION_INT in wall Hz: 10 per second of flight at x8
        "output": {"time_base": "fusion", "odometry_frame": "LOCAL_FRD",
                   "estimator_type": "VIO", "global_position_rate_hz": 80.0},
        "health": {"log_period_s": 2.0},
        "fusion": fusion})


def test_daemon_fuses_rotor_drag_through_a_gnss_outage(tmp_path):
    sim, frames = _flight()
    yaw0 = float(np.degrees(sim.traj.state_at(np.array([5.0])).euler_rad[0, 2]))
    port = free_udp_port()
    daemon = DaemonProcess(_config(port, yaw0 + 1.5), tmp_path)    # a compass 1.5 deg off
    try:
        daemon.wait_ready()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        got, _ = send_paced(frames, ("127.0.0.1", port), SPEEDUP, sock,
                            on_idle=daemon.notify.poll)

        def done(g):
            gp = [m for _, m in decode(g[-40:]) if m.get_type() == "GLOBAL_POSITION_INT"]
            return bool(gp) and gp[-1].time_boot_ms / 1e3 > DURATION_S - 0.5
        receive_until(sock, got, done, 30.0, on_idle=daemon.notify.poll)
        sock.close()
        rc = daemon.terminate()
    finally:
        daemon.kill()
    log_text = daemon.log.read_text()
    assert rc == 0, log_text
    stats = json.loads(daemon.stats.read_text())
    assert stats["core"]["drag"] > 300, stats["core"]                 # 5 Hz while airborne
    assert "rotor-drag aided while airborne" in log_text, log_text[-3000:]

    gp = [m for _, m in decode(got) if m.get_type() == "GLOBAL_POSITION_INT"]
    t = np.array([m.time_boot_ms for m in gp]) / 1e3
    st = sim.traj.state_at(t)
    e = position_error_ned_m(np.radians([m.lat * 1e-7 for m in gp]),
                             np.radians([m.lon * 1e-7 for m in gp]),
                             np.array([m.alt * 1e-3 for m in gp]), st.lat_rad, st.lon_rad,
                             st.h_m)
    e_h = np.hypot(e[:, 0], e[:, 1])
    with_gnss = (t > 30.0) & (t < OUTAGE[0])
    end = t > DURATION_S - 1.0
    assert with_gnss.sum() > 100 and end.any(), (with_gnss.sum(), t[-5:])   # fewer: a loaded machine
    assert e_h[with_gnss].max() < 5.0, e_h[with_gnss].max()
    assert e_h[end].max() < 20.0, e_h[end].max()
