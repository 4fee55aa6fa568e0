"""What the load and soak benchmarks measure on one daemon+emulator flight
(``sim_link.loopback_flight.fly``): the daemon's resident memory over time, its CPU, its
drop counters (transport queues, reorder window, late samples), the rate of its outputs
in wall time, and the horizontal error of GLOBAL_POSITION_INT against truth by window."""
from __future__ import annotations

import os
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def long_scenario(motion_s: float):
    """The paper-rvs vehicle flying a racetrack (cruise, 180 deg turns) for ``motion_s`` s
    of motion, GNSS all along: the error is the GNSS-aided one, bounded by physics."""
    from sim_link.scenario import load_scenario
    from sim_link.trajectory import Segment
    scn = load_scenario("paper-rvs")
    lap = (Segment("cruise", duration_s=60.0), Segment("turn", bank_deg=25.0, heading_change_deg=180.0))
    n = int(motion_s / 90.0) + 2
    segs = (Segment("accelerate", to_speed_mps=45.0, duration_s=20.0),) + lap * n
    traj = replace(scn.trajectory, segment=segs, duration_s=motion_s, heading_deg=0.0)
    return replace(scn, name=f"racetrack-{motion_s:g}s", trajectory=traj,
                   timeline=replace(scn.timeline, gnss_on_s=0.0, gnss_lost_s=None))


def summarize(r, *, hold_s: float, speedup: float, warmup_wall_s: float, window_s: float) -> dict:
    """The figures of one flight (JSON-ready)."""
    rss = np.array(r.rss_mb) if r.rss_mb else np.zeros((0, 2))
    after = rss[rss[:, 0] >= warmup_wall_s] if len(rss) else rss
    st = r.stats
    rows = r.emulator.scorer.series("global_position_int")
    t_m = rows[:, 0] - hold_s
    windows = {}
    for a in np.arange(0.0, float(t_m.max()) if len(t_m) else 0.0, window_s):
        sel = (t_m >= a) & (t_m < a + window_s)
        if sel.sum() > 3:
            windows[f"{a:g}"] = round(float(np.sqrt(np.nanmean(rows[sel, 1] ** 2))), 2)
    rx = r.report.get("received", {})
    wall = r.report.get("wall_s") or float("nan")
    return {
        "speedup": speedup, "wall_s": round(wall, 1), "completed": r.report.get("completed"),
        "daemon_exit": r.returncode, "load_average": os.getloadavg(),
        "rss_mb": {"start": round(float(rss[0, 1]), 1) if len(rss) else None,
                   "after_warmup": round(float(after[0, 1]), 1) if len(after) else None,
                   "end": round(float(rss[-1, 1]), 1) if len(rss) else None,
                   "max": round(float(rss[:, 1].max()), 1) if len(rss) else None,
                   "growth_after_warmup": round(float(after[-1, 1] - after[0, 1]), 2) if len(after) else None,
                   "warmup_wall_s": warmup_wall_s},
        "daemon_cpu_percent_of_one_core": round(100.0 * (r.cpu_s or 0.0) / wall, 1),
        "inputs_sent_hz_wall": {k: round(v["rate_wall_hz"] or 0.0, 1) for k, v in r.report["sent"].items()
                                if k in ("HIGHRES_IMU", "GPS_INPUT", "OPTICAL_FLOW")},
        "outputs_received_hz_wall": {k: round(n / wall, 1) for k, n in rx.items()
                                     if k in ("ODOMETRY", "GLOBAL_POSITION_INT", "HEARTBEAT")},
        "drops": {"transport_rx_dropped": {n: t.get("rx_dropped", 0) for n, t in st.get("transports", {}).items()},
                  "aligner": {k: v for k, v in st.get("aligner", {}).items()
                              if k in ("late_dropped", "late_fused", "forced", "imu_not_increasing")},
                  "codec_lost_frames": sum(c.get("lost_frames", 0) for c in st.get("codecs", {}).values())},
        "latency_ms": st.get("latency"),
        "emulator_late_over_50ms": r.report["send_lateness"]["late_over_50ms"],
        "err_h_rms_m_by_window": windows,
        "modes": [(round(m["t_motion_s"], 1), m["mode"]) for m in r.report.get("modes", [])],
    }
