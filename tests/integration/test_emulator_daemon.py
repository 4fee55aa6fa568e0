"""End to end over real loopback UDP: the emulator (as the flight controller) -> the daemon
(``kns run``, a subprocess, configured by config/loopback.toml) -> the daemon's outputs
decoded with pymavlink and scored against truth, in an accelerated, shortened paper-rvs
flight.

GIVEN the paper-rvs vehicle, 35 s on the ground, then 95 s of flight (take-off run, turn
to 120 deg, climb): GNSS until 50 s of motion, lost for good; the RVS blind from 65 to
77 s; played at x10 (about 13 s of wall time)
WHEN the daemon flies it with config/loopback.toml (its ports moved to free ones, and its
flat terrain set to the scenario's, which the file does not know)
THEN the modes go align -> inertial -> gnss (on the ground and in flight) -> rvs ->
inertial (RVS blind) -> rvs; every output field is as configured and consistent; the
accuracy is that of the same fusion core run offline on the same samples within a
stated margin, and within absolute bounds.
"""
from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import socket
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_link.emulator import Emulator, EmulatorConfig
from sim_link.scenario import load_scenario
from sim_link.trajectory import Segment

ROOT = Path(__file__).resolve().parents[2]
LOOPBACK = ROOT / "config" / "loopback.toml"
SPEEDUP = 5.0                     # x5: the daemon keeps up with a quarter of a core (a busy machine)
HOLD_S = 35.0
FLIGHT_S = 95.0                    # s of motion
GNSS_LOST_S = 50.0                 # s of motion
RVS_BLIND_S = (65.0, 12.0)         # start (s of motion), duration
SETTLE_S = 8.0                     # after a mode change, s, before accuracy windows start
pytestmark = pytest.mark.skipif(not (ROOT / "kns_service" / "commands" / "run.py").exists() or not LOOPBACK.exists(),
                                reason="the daemon (kns run, config/loopback.toml) is not built yet")


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def flight_scenario():
    scn = load_scenario("paper-rvs")
    segs = (Segment("accelerate", to_speed_mps=45.0, duration_s=20.0),
            Segment("turn", bank_deg=30.0, heading_change_deg=120.0),
            Segment("climb", dh_m=150.0, rate_mps=6.0))
    traj = replace(scn.trajectory, segment=segs, duration_s=FLIGHT_S, heading_deg=0.0)
    tl = replace(scn.timeline, gnss_on_s=0.0, gnss_lost_s=GNSS_LOST_S)
    rvs = replace(scn.rvs, outages=(RVS_BLIND_S,))
    return replace(scn, name="paper-rvs-short", trajectory=traj, timeline=tl, rvs=rvs)


def daemon_config(scn, ports: dict[str, int]) -> str:
    """config/loopback.toml on free ports, with the scenario's flat terrain."""
    text = LOOPBACK.read_text()
    for default, port in ((14550, ports["fc"]), (14560, ports["imu"]), (14561, ports["rvs"]), (14562, ports["gnss"])):
        assert f"127.0.0.1:{default}" in text
        text = text.replace(f"127.0.0.1:{default}", f"127.0.0.1:{port}")
    if "[fusion.terrain]" not in text:
        text += f"\n[fusion.terrain]\nelevation_m = {scn.rvs.terrain_elevation_m}\n"
    return text


class Recording(Emulator):
    """The emulator, keeping every message the daemon sends (for the field checks)."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.got: list[tuple[float, object]] = []

    def _handle(self, msg, fc_rx_s):
        self.got.append((fc_rx_s, msg))
        super()._handle(msg, fc_rx_s)


def offline_errors(emu: Emulator, fusion_cfg):
    """The same samples through the fusion core in-process (the bench's code path):
    horizontal position error (m) and velocity error (m/s) at 1 Hz, by mode."""
    from kns_service.fusion import FusionCore
    from kns_service.nav import earth
    from sim_link.stream import SimulatedFlight

    sim = SimulatedFlight(emu.scenario, seed=emu.cfg.seed)
    core = FusionCore(fusion_cfg)
    out = []
    next_t = 1.0
    for t_s, s in sim.samples():
        core.push(s, t_s)
        if t_s >= next_t:
            next_t += 1.0
            sol = core.solution()
            if sol is None or not sol.valid:
                continue
            st = sim.traj.state_at([t_s])
            e = earth.position_error_ned_m(sol.lat_rad, sol.lon_rad, sol.h_m, st.lat_rad[0], st.lon_rad[0], st.h_m[0])
            out.append((t_s, sol.mode, float(np.hypot(e[0], e[1])), float(np.linalg.norm(np.array(sol.v_n_mps) - st.v_n_mps[0]))))
    return out


def test_emulator_daemon_end_to_end(tmp_path):
    from kns_service.config import parse_config_text

    scn = flight_scenario()
    ports = {k: free_udp_port() for k in ("fc", "imu", "rvs", "gnss")}
    text = daemon_config(scn, ports)
    cfg_path = tmp_path / "kns.toml"
    cfg_path.write_text(text)
    daemon_cfg = parse_config_text(text)
    log = open(tmp_path / "daemon.log", "wb")
    env = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}
    stats_path = tmp_path / "stats.json"
    proc = subprocess.Popen([sys.executable, "-m", "kns_service.cli", "run", "--config", str(cfg_path),
                             "--stats", str(stats_path)], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env)
    try:
        emu = Recording(EmulatorConfig(scenario=scn, seed=2, speedup=SPEEDUP,
                                       target_url=f"udpout:127.0.0.1:{ports['fc']}", bind_port=free_udp_port(),
                                       ground_hold_s=HOLD_S, wait_peer_s=40.0, require_peer=True, linger_s=0.5,
                                       pace_lag_s=1.0))      # a loaded machine slows the flight
        report = asyncio.run(asyncio.wait_for(emu.run(), 240.0))
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        log.close()
    daemon_log = (tmp_path / "daemon.log").read_text(errors="replace")
    assert proc.returncode == 0, daemon_log[-3000:]
    emu.write_report(tmp_path / "report", report)
    assert report["completed"] and report["peer_seen"]
    t0 = HOLD_S

    # --- modes: at the scripted times, on the fusion timeline (device time: a loaded machine
    # delays the daemon's announcements, not the times they are about) -----------------------
    fc0 = report["clocks"]["fc_at_flight_start_s"]
    daemon_modes = json.loads(stats_path.read_text())["modes"]
    modes = [(new, t - fc0 - t0) for t, _, new, _ in daemon_modes]
    names = [m for m, _ in modes]
    # and announced: the same changes reached the flight controller as STATUSTEXT
    assert [m["mode"] for m in report["modes"]] == names, report["modes"]
    mc = daemon_cfg.fusion.modes
    assert names[:2] == ["inertial", "gnss"], modes                     # aligned on the ground, GNSS fused
    i_rvs = names.index("rvs")
    assert names[i_rvs:i_rvs + 3] == ["rvs", "inertial", "rvs"], modes   # GNSS lost; RVS blind: coasting, back
    # timeouts counted from the last fix (1 s before the loss) / the last RVS epoch
    last_fix_s, last_rvs_s = GNSS_LOST_S - 1.0, RVS_BLIND_S[0] - 0.1
    for (_, t), want in zip(modes[i_rvs:i_rvs + 3], (last_fix_s + mc.gnss_timeout_s, last_rvs_s + mc.rvs_timeout_s,
                                                    sum(RVS_BLIND_S))):
        assert want - 1.0 < t < want + 1.5, modes

    # --- every output field -------------------------------------------------------------
    got = {}
    for _, m in emu.got:
        got.setdefault(m.get_type(), []).append(m)
    out_cfg = daemon_cfg.output
    hb = got["HEARTBEAT"]
    assert {(m.get_srcSystem(), m.get_srcComponent(), m.type) for m in hb} == {
        (out_cfg.system_id, out_cfg.component_id, mavlink.MAV_TYPE_ONBOARD_CONTROLLER)}
    odo = got["ODOMETRY"]
    want_frame = getattr(mavlink, f"MAV_FRAME_{out_cfg.odometry_frame}")
    assert {(m.frame_id, m.child_frame_id, m.estimator_type) for m in odo} == {
        (want_frame, mavlink.MAV_FRAME_BODY_FRD, getattr(mavlink, f"MAV_ESTIMATOR_TYPE_{out_cfg.estimator_type}"))}
    assert all(abs(np.linalg.norm(m.q) - 1.0) < 1e-5 for m in odo)
    ck = report["checks"]["odometry"]
    assert ck["pose_cov_not_pd"] == ck["vel_cov_not_pd"] == ck["pose_cov_unknown"] == ck["vel_cov_unknown"] == 0
    assert ck["unsupported_frame"] == 0 and ck["quat_not_unit"] == 0
    # reset_counter: bumped at each discontinuity (alignment, acquisitions), never going back;
    # a lagging daemon skips the outputs of a backlog, and with them some bumps (seen: 0 -> 3
    # at the alignment, beside two busy loops)
    rc = [c["to"] for c in ck["reset_counter_changes"]]
    steps = [(b - a) % 256 for a, b in zip([0] + rc, rc)]
    assert rc and all(1 <= d <= 4 for d in steps) and sum(steps) <= 4, ck["reset_counter_changes"]
    # quality: high under GNSS, falling while coasting on RVS and inertial -- judged on its
    # upper envelope, the outputs that arrived fresh (a loaded machine delays some, and their
    # quality falls with their age: the daemon grows their covariance by what may happen
    # meanwhile): the best quality of each 2 s of flight
    t_m = np.array([m.time_usec * 1e-6 for m in odo]) - fc0 - t0
    q = np.array([m.quality for m in odo])

    def envelope(lo, hi):
        edges = np.arange(lo, hi + 1e-9, 2.0)
        k = np.digitize(t_m, edges)
        return np.array([q[k == j].max() for j in range(1, len(edges)) if (k == j).any()])
    q_gnss = envelope(30.0, GNSS_LOST_S)
    blind = envelope(RVS_BLIND_S[0] + 3, sum(RVS_BLIND_S))
    assert q_gnss.size >= 5 and blind.size >= 3, (q_gnss, blind)
    assert q_gnss.min() >= 80 and blind[-1] < blind[0] <= q_gnss.max()
    assert np.sum(np.diff(blind) > 0) <= 1, blind          # at most one late-arrival blip
    # rates: ODOMETRY and GLOBAL_POSITION_INT at their configured wall rates (from alignment
    # on), never faster; a loaded machine makes the daemon skip the outputs of a backlog
    def wall_hz(name):
        t = np.array([fc for fc, m in emu.got if m.get_type() == name]) / SPEEDUP
        return (len(t) - 1) / (t[-1] - t[0])
    for name, hz in (("ODOMETRY", out_cfg.odometry_rate_hz),
                     ("GLOBAL_POSITION_INT", out_cfg.global_position_rate_hz)):
        assert 0.5 * hz <= wall_hz(name) <= 1.1 * hz, (name, wall_hz(name), hz)
    gpi = got["GLOBAL_POSITION_INT"]
    assert all(m.hdg != 0xFFFF for m in gpi[-20:])
    assert ck["odometry_vs_global_m"] < 1.0                          # the two messages agree
    if out_cfg.estimator_status_rate_hz > 0:
        es = got["ESTIMATOR_STATUS"]
        assert es and all(math.isfinite(m.pos_horiz_accuracy) and m.pos_horiz_accuracy > 0 for m in es)
    # outputs on the flight controller's clock (time_base = "fusion" in mavlink mode), fresh
    tb = report["time_base"]["odometry"]
    if out_cfg.time_base == "fusion":
        assert tb["fc"] >= 0.98 * sum(tb.values()), tb
    assert report["age"]["odometry"]["mean_wall_s"] < 0.1
    assert report["timesync"]["requests_answered"] > 0

    # --- accuracy -----------------------------------------------------------------------
    # absolute bounds (m, m/s, deg): GNSS 5 / 0.3 once acquired; RVS 30 / 1.5 (the paper's
    # bound on the SKO of the RVS velocity error), attitude 0.5, height 15
    odo_by = report["scores"]["odometry"]["by_mode"]
    rows = emu.scorer.series("odometry")
    t_r = rows[:, 0] - t0
    late_gnss = rows[(t_r > 30) & (t_r < GNSS_LOST_S)]
    assert np.max(late_gnss[:, 1]) < 5.0 and np.max(late_gnss[:, 3]) < 0.3
    assert odo_by["rvs"]["pos_h_m"]["max"] < 30.0 and odo_by["rvs"]["vel_mps"]["max"] < 1.5
    assert odo_by["rvs"]["att_deg"]["max"] < 0.5
    assert abs(odo_by["rvs"]["pos_v_m"]["max"]) < 15.0
    # the same samples through the core offline (the bench's code path, increments instead
    # of MAVLink's float32 mean rates, no clocks to align): the daemon's horizontal RMS
    # within 1 m + 20 % of it, its largest velocity error within 0.1 m/s + 50 %
    off = offline_errors(emu, daemon_cfg.fusion)
    off_t = np.array([o[0] for o in off]) - t0
    off_h = np.array([o[2] for o in off])
    off_v = np.array([o[3] for o in off])
    for lo, hi in ((30.0, GNSS_LOST_S), (GNSS_LOST_S + SETTLE_S, FLIGHT_S)):
        sel_d = (t_m > lo) & (t_m < hi)
        sel_o = (off_t > lo) & (off_t < hi)
        rms_d = float(np.sqrt(np.mean(rows[sel_d, 1] ** 2)))
        rms_o = float(np.sqrt(np.mean(off_h[sel_o] ** 2)))
        assert rms_d < 1.2 * rms_o + 1.0, (lo, hi, rms_d, rms_o)
        assert np.max(rows[sel_d, 3]) < 1.5 * np.max(off_v[sel_o]) + 0.1, (lo, hi)
