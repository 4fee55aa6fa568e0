"""Per-sample CPU cost of the daemon's processing, in process: a simulated flight's MAVLink
frames (what a flight controller sends: HIGHRES_IMU 100 Hz, GPS_INPUT 1 Hz,
DISTANCE_SENSOR + OPTICAL_FLOW 10 Hz) fed one datagram per chunk to
``kns_service.app.NavPipeline.on_chunk``, no sockets, no recorder. Prints one JSON object.

The flight: the paper-rvs vehicle, 40 s at rest (alignment), then its first segments; GNSS
from the start, lost for good at 120 s; RVS throughout; 160 s of device time in all
(16 000 IMU samples, 1 600 Doppler samples). The frames are received 10 times faster
than their device time, as from the emulator's ``--speedup 10``: 1 000 IMU + 100 Doppler
+ 100 radar + 10 GNSS samples per second of the monotonic clock, the load of a 1 kHz IMU
(outputs at their configured rates on the monotonic clock: ODOMETRY 50 Hz, one per 20 IMU
samples). Figures (CPU time, ``time.process_time``; the best of ``--repeat`` passes, each
on a new pipeline):

- ``per_chunk_us``: the whole pass over the number of chunks (codec, validation, time
  alignment, fusion, outputs);
- ``x_real_time_1khz``: the pass's monotonic duration (flight / 10) over its CPU time;
- ``per_imu_us``, ``per_doppler_us``, ``per_radar_us``, ``per_gnss_us``: inside
  ``FusionCore.push`` per sample of that kind once aligned, and ``per_output_us`` per
  output instant (solution, predictor, frames), from passes of their own (timing each call
  adds its overhead).

``--save FILE`` writes the output solutions and the mode transitions to an ``.npz``;
``--check FILE`` compares this code's against a saved file (another version's): the largest
position (m), velocity (m/s), quaternion and covariance differences, and whether the modes
and their transitions are identical.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DURATION_S = 160.0
GNSS_LOST_S = 120.0
HOLD_S = 40.0
SPEEDUP = 10.0          # monotonic clock 10 times slower than device time: 1 kHz of IMU

CONFIG = """
[[input]]
name = "fc"
url = "udp:127.0.0.1:14550"
protocol = "mavlink"
fc = true
mavlink.allowed_systems = [1]

[fusion]
imu_rate_hz = 100.0

[fusion.alignment]
heading_source = "gnss"

[fusion.terrain]
elevation_m = 100.0

[timing]
reorder_window_s = 0.01

[output]
time_base = "fusion"
odometry_rate_hz = 50.0
odometry_frame = "LOCAL_FRD"
estimator_type = "VIO"
global_position_rate_hz = 10.0
gps_input_rate_hz = 0.0
estimator_status_rate_hz = 1.0

[recorder]
enabled = false
"""


def flight_frames():
    """(t_s device time, is_imu, frame bytes) of the simulated flight, in time order."""
    from drivers.codecs.mavlink import MavlinkEncoder
    from drivers.samples import ImuSample
    from sim_link.scenario import load_scenario
    from sim_link.stream import SimulatedFlight
    from sim_link.trajectory import Segment

    scn = load_scenario("paper-rvs")
    segs = (Segment("hold", duration_s=HOLD_S),) + scn.trajectory.segment[:5]
    tl = replace(scn.timeline, gnss_on_s=0.0, gnss_lost_s=GNSS_LOST_S, rvs_on_s=0.0)
    scn = replace(scn, trajectory=replace(scn.trajectory, segment=segs, duration_s=DURATION_S,
                                          heading_deg=120.0), timeline=tl)
    enc = MavlinkEncoder(1, 1)
    return [(t, isinstance(s, ImuSample), enc.encode(s))
            for t, s in SimulatedFlight(scn, seed=3).samples() if t <= DURATION_S]


class _Timer:
    """Wraps a bound method of ``owner``: CPU time and calls per key (``key(args, result)``,
    or None not to count the call)."""

    def __init__(self, owner, name: str, key):
        self.inner = getattr(owner, name)
        self.key = key
        self.cpu_s: dict[str, float] = {}
        self.n: dict[str, int] = {}
        setattr(owner, name, self)

    def __call__(self, *args, **kw):
        t0 = time.process_time()
        out = self.inner(*args, **kw)
        dt = time.process_time() - t0
        k = self.key(args, out)
        if k is None:
            return out
        self.cpu_s[k] = self.cpu_s.get(k, 0.0) + dt
        self.n[k] = self.n.get(k, 0) + 1
        return out

    def per_call_us(self) -> dict[str, float]:
        return {k: self.cpu_s[k] / self.n[k] * 1e6 for k in self.n}


def run_pass(frames, timed: bool = False):
    """One pass on a new pipeline: (CPU s, solutions, mode transitions, timers)."""
    from kns_service.app import NavPipeline
    from kns_service.config import parse_config_text

    sols = []
    pipe = NavPipeline(parse_config_text(CONFIG),
                       on_solution=lambda t, sol: sols.append(sol), wall_clock=lambda: 0.0)
    timers = None
    if timed:
        core = pipe.core
        timers = (_Timer(core, "push", lambda a, _: None if core.filter is None
                         else type(a[0]).__name__),
                  _Timer(pipe, "_outputs", lambda a, emitted: "output" if emitted else None))
    on_chunk = pipe.on_chunk
    t0 = time.process_time()
    for t_s, _, frame in frames:
        on_chunk("fc", frame, t_s / SPEEDUP)
    cpu_s = time.process_time() - t0
    transitions = [(float(t.t_s), t.old, t.new, t.reason) for t in pipe.core.modes.transitions]
    return cpu_s, sols, transitions, timers


def solution_arrays(sols, transitions) -> dict:
    """The solutions as arrays (t, lat/lon rad, h m, v_n m/s, q_nb, covariance diagonals)."""
    return {
        "t_s": np.array([s.t_s for s in sols]),
        "lat_rad": np.array([s.lat_rad for s in sols]),
        "lon_rad": np.array([s.lon_rad for s in sols]),
        "h_m": np.array([s.h_m for s in sols]),
        "v_n_mps": np.array([s.v_n_mps for s in sols]),
        "q_nb": np.array([s.q_nb for s in sols]),
        "cov_pos_diag_m2": np.array([np.diag(s.cov_pos_ned_m2) for s in sols]),
        "cov_vel_diag_m2ps2": np.array([np.diag(s.cov_vel_ned_m2ps2) for s in sols]),
        "mode": np.array([s.mode for s in sols]),
        "transitions": np.array([json.dumps(transitions)]),
    }


def compare(a: dict, b: dict) -> dict:
    """Largest differences of solutions ``a`` from the reference ``b``."""
    if a["t_s"].shape != b["t_s"].shape or not np.array_equal(a["t_s"], b["t_s"]):
        return {"same_output_instants": False}
    r_m = 6.378e6
    dpos = np.stack([(a["lat_rad"] - b["lat_rad"]) * r_m,
                     (a["lon_rad"] - b["lon_rad"]) * r_m * np.cos(b["lat_rad"]),
                     a["h_m"] - b["h_m"]], axis=-1)
    dvel = a["v_n_mps"] - b["v_n_mps"]
    speed = np.maximum(np.linalg.norm(b["v_n_mps"], axis=-1), 1.0)

    def rel(k):
        return float(np.nanmax(np.abs(a[k] - b[k]) / np.abs(b[k])))
    return {
        "same_output_instants": True,
        "max_pos_diff_m": float(np.nanmax(np.abs(dpos))),
        "max_vel_diff_mps": float(np.nanmax(np.abs(dvel))),
        "max_vel_rel_diff": float(np.nanmax(np.abs(dvel) / speed[:, None])),
        "max_quat_diff": float(np.nanmax(np.abs(a["q_nb"] - b["q_nb"]))),
        "max_cov_pos_rel_diff": rel("cov_pos_diag_m2"),
        "max_cov_vel_rel_diff": rel("cov_vel_diag_m2ps2"),
        "modes_identical": bool(np.array_equal(a["mode"], b["mode"])),
        "transitions_identical": str(a["transitions"][0]) == str(b["transitions"][0]),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3, help="passes; the best is reported")
    ap.add_argument("--save", help="write the solutions to this .npz")
    ap.add_argument("--check", help="compare the solutions with this .npz")
    args = ap.parse_args()
    logging.disable(logging.WARNING)       # the flight's mode changes and notices

    load0 = os.getloadavg()
    frames = flight_frames()
    run_pass(frames[: len(frames) // 4])             # imports, numba, caches
    repeat = max(1, args.repeat)
    cpu_s, sols, transitions, _ = min((run_pass(frames) for _ in range(repeat)),
                                      key=lambda r: r[0])
    per: dict[str, float] = {}
    for _ in range(repeat):
        for tm in run_pass(frames, timed=True)[3]:
            for k, us in tm.per_call_us().items():
                per[k] = min(per.get(k, math.inf), us)
    n_chunks = len(frames)
    flight_s = frames[-1][0] - frames[0][0]
    out = {
        "benchmark": "pipeline",
        "flight_s": round(flight_s, 2), "speedup": SPEEDUP, "chunks": n_chunks,
        "imu_samples": sum(1 for f in frames if f[1]),
        "output_instants": len(sols),
        "cpu_s": round(cpu_s, 3),
        "per_chunk_us": round(cpu_s / n_chunks * 1e6, 1),
        "x_real_time_1khz": round(flight_s / SPEEDUP / cpu_s, 2),
        "per_imu_us": round(per.get("ImuSample", math.nan), 1),
        "per_doppler_us": round(per.get("DopplerVelocity", math.nan), 1),
        "per_radar_us": round(per.get("RadarAltitude", math.nan), 1),
        "per_gnss_us": round(per.get("GnssFix", math.nan), 1),
        "per_output_us": round(per.get("output", math.nan), 1),
        "modes": [t[2] for t in transitions],
        "machine": {"cpus": os.cpu_count(), "load_avg_before": [round(x, 2) for x in load0],
                    "load_avg_after": [round(x, 2) for x in os.getloadavg()]},
    }
    arrays = solution_arrays(sols, transitions)
    if args.save:
        np.savez(args.save, **arrays)
    if args.check:
        with np.load(args.check) as ref:
            out["check"] = compare(arrays, dict(ref))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
