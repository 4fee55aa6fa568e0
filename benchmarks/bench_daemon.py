"""Daemon benchmark: `kns run` in its own process fed over UDP loopback by a sender in
another process, in real time (no speedup). Prints one JSON object.

Run A: IMU 200 Hz (HIGHRES_IMU) + GNSS 1 Hz (GPS_INPUT) + RVS 10 Hz (DISTANCE_SENSOR +
OPTICAL_FLOW), recorder off. Measured over a window in GNSS-aided flight:
- ``cpu_percent_of_one_core``: the daemon process's CPU time (psutil, user + system) over
  the window / the window's wall time;
- ``latency_internal_ms``: inside the daemon, from an IMU datagram's receive stamp to the
  ODOMETRY it causes having been sent (the daemon's stats);
- ``latency_end_to_end_ms``: from the sender's sendto of an IMU frame to its recv of the
  ODOMETRY stamped with that IMU sample's time (time_base = "fusion"), both clocks the
  same host's monotonic clock: two loopback hops included.
Run B: IMU 1000 Hz, same aiding: frames sent vs IMU samples accepted by the daemon's
codec, MAVLink sequence gaps, transport queue drops.

Targets (issue 6): CPU <= 10 % of one core, latency <= 1 ms median / 3 ms p99, no sample
dropped at 1000 Hz. The machine's load average is printed with the figures: on a shared
machine the latencies are those of a contended CPU.
"""
from __future__ import annotations

import json
import math
import multiprocessing
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

HOLD_S = 6.0


def _flight(imu_rate_hz: float, duration_s: float):
    from sim_link.scenario import load_scenario
    from sim_link.stream import SimulatedFlight
    from sim_link.trajectory import Segment

    scn = load_scenario("paper-rvs")
    segs = (Segment("hold", duration_s=HOLD_S),) + scn.trajectory.segment[:3]
    scn = replace(scn, trajectory=replace(scn.trajectory, segment=segs, duration_s=duration_s),
                  timeline=replace(scn.timeline, gnss_on_s=0.0, gnss_lost_s=None, rvs_on_s=0.0,
                                   imu_rate_hz=imu_rate_hz))
    return SimulatedFlight(scn, seed=7, imu_rate_hz=imu_rate_hz)


def _frames(imu_rate_hz: float, duration_s: float):
    from drivers.codecs.mavlink import MavlinkEncoder
    from drivers.samples import ImuSample
    enc = MavlinkEncoder(1, 1)
    return [(t, isinstance(s, ImuSample), enc.encode(s))
            for t, s in _flight(imu_rate_hz, duration_s).samples() if t <= duration_s]


def _config(port: int, imu_rate_hz: float) -> str:
    return f"""
[[input]]
name = "fc"
url = "udp:127.0.0.1:{port}"
fc = true

[fusion]
imu_rate_hz = {imu_rate_hz}

[fusion.alignment]
static_s = 3.0

[timing]
reorder_window_s = 0.01

[output]
time_base = "fusion"
odometry_rate_hz = 50.0
global_position_rate_hz = 10.0

[health]
log_period_s = 10.0

[logging]
level = "WARNING"
"""


def _sender(frames, port: int, result, t_start_mono: float) -> None:
    """Real-time sender: returns sendto times of IMU frames by time_usec and recv times of
    ODOMETRY by time_usec."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    mav = mavlink.MAVLink(None)
    sent, odo = {}, {}

    def drain():
        while True:
            try:
                data = sock.recv(65536)
            except BlockingIOError:
                return
            now = time.monotonic()
            for m in mav.parse_buffer(data) or []:
                if m.get_type() == "ODOMETRY":
                    odo[m.time_usec] = now

    t0 = t_start_mono - frames[0][0]
    for t_s, is_imu, frame in frames:
        while (wait := t0 + t_s - time.monotonic()) > 0:
            if select.select([sock], [], [], min(wait, 0.002))[0]:
                drain()
        sock.sendto(frame, ("127.0.0.1", port))
        if is_imu:
            sent[round(t_s * 1e6)] = time.monotonic()
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        if select.select([sock], [], [], 0.05)[0]:
            drain()
    result.put((sent, odo))


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run(imu_rate_hz: float, duration_s: float, window_s: tuple[float, float]) -> dict:
    import psutil

    frames = _frames(imu_rate_hz, duration_s)
    port = _free_port()
    tmp = Path(tempfile.mkdtemp(prefix="kns-bench-"))
    cfg = tmp / "kns.toml"
    cfg.write_text(_config(port, imu_rate_hz))
    stats_path = tmp / "stats.json"
    daemon = subprocess.Popen([sys.executable, "-m", "kns_service.cli", "run", "--config", str(cfg),
                               "--stats", str(stats_path)], cwd=ROOT, stderr=subprocess.DEVNULL)
    proc = psutil.Process(daemon.pid)
    time.sleep(6.0)                                    # imports, numba cache, sockets bound
    ctx = multiprocessing.get_context("fork")
    q = ctx.Queue()
    t_start = time.monotonic() + 0.5
    sender = ctx.Process(target=_sender, args=(frames, port, q, t_start))
    sender.start()
    time.sleep(max(0.0, t_start + window_s[0] - time.monotonic()))
    c0, w0 = proc.cpu_times(), time.monotonic()
    time.sleep(window_s[1] - window_s[0])
    c1, w1 = proc.cpu_times(), time.monotonic()
    sent, odo = q.get(timeout=duration_s + 30)
    sender.join()
    daemon.send_signal(signal.SIGTERM)
    daemon.wait(30)
    stats = json.loads(stats_path.read_text())
    cpu = (c1.user - c0.user + c1.system - c0.system) / (w1 - w0) * 100.0
    e2e = np.array([odo[k] - sent[k] for k in odo if k in sent]) * 1e3
    n_imu = sum(1 for f in frames if f[1])
    accepted = stats["codecs"].get("fc/HIGHRES_IMU:0", {}).get("accepted", 0)
    return {
        "imu_rate_hz": imu_rate_hz,
        "duration_s": duration_s,
        "cpu_window_s": [window_s[0], window_s[1]],
        "cpu_percent_of_one_core": round(cpu, 2),
        "latency_internal_ms": {k: round(v, 3) if isinstance(v, float) else v
                                for k, v in stats["latency"].items()},
        "latency_end_to_end_ms": {"n": int(e2e.size),
                                  "median": round(float(np.median(e2e)), 3) if e2e.size else None,
                                  "p99": round(float(np.percentile(e2e, 99)), 3) if e2e.size else None},
        "odometry_sent": stats["outputs"]["sent"].get("ODOMETRY", 0),
        "imu_frames_sent": n_imu,
        "imu_samples_accepted": accepted,
        "imu_dropped": n_imu - accepted,
        "mavlink_lost_frames": stats["codecs"].get("fc", {}).get("lost_frames", 0),
        "transport_rx_dropped": stats["transports"]["fc"]["rx_dropped"],
        "late_dropped": stats["aligner"]["late_dropped"],
        "modes": [m[2] for m in stats["modes"]],
    }


def main() -> None:
    load0 = os.getloadavg()
    a = _run(200.0, 40.0, (15.0, 38.0))
    b = _run(1000.0, 20.0, (8.0, 18.0))
    out = {
        "benchmark": "daemon",
        "run_200hz": a,
        "run_1000hz": b,
        "targets": {"cpu_percent_of_one_core_max": 10.0, "latency_median_ms_max": 1.0,
                    "latency_p99_ms_max": 3.0, "dropped_at_1000hz": 0},
        "met": {"cpu": a["cpu_percent_of_one_core"] <= 10.0,
                "latency_median": (a["latency_internal_ms"].get("median_ms") or math.inf) <= 1.0,
                "latency_p99": (a["latency_internal_ms"].get("p99_ms") or math.inf) <= 3.0,
                "no_drops_1000hz": b["imu_dropped"] == 0 and b["transport_rx_dropped"] == 0},
        "machine": {"cpus": os.cpu_count(), "load_avg_before": [round(x, 2) for x in load0],
                    "load_avg_after": [round(x, 2) for x in os.getloadavg()]},
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
