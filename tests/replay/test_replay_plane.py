"""The fixed-wing log with a 10 Hz IMU (the shared ArduPlane 3.1.2 log), default settings.

GIVEN `arduplane-3.1.2-pxf-329.bin` (10 Hz IMU, DCM attitude, circling for minutes)
WHEN it is replayed as `kns replay LOG` replays it, then with 30 s GNSS outages every 30 s
(two runs of outages 60 s apart, as benchmarks/real_logs_table.py)
THEN the gyro/accel scale states are on (a fixed-wing's long turns make a scale error a
steady rate error the bias states would otherwise take) and the zero-sideslip model with
its wind states; the tilt against the autopilot is within 5 deg rms over the log, the low
IMU rate is warned about, and the outage ends are honest (error over sigma rms within
[0.3, 1.5]) and better than dead reckoning in at least 90 % of the windows.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.logs import read_log
from kns_service.logreplay import DEFAULT_PROFILE, ReplayOptions, load_fusion_config, replay_log
from tests.replay.outage_windows import tiled_outage_ends

PLANE = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "logs" / \
    "arduplane-3.1.2-pxf-329.bin"
pytestmark = pytest.mark.skipif(not PLANE.exists(), reason="shared logs not present")
FIRST_OUTAGE_S = 27.0          # 20 s after the first GNSS fusion


def test_plane_scale_states_tilt_and_outages():
    log = read_log(PLANE)
    cfg = load_fusion_config(DEFAULT_PROFILE)
    s = replay_log(log, cfg, ReplayOptions()).summary
    assert s["config"]["scale_factors"] and s["config"]["sideslip"]
    assert not s["config"]["rotor_drag"] and s["fusion_counters"]["sideslip"] > 30  # 46: it flies from 200 s
    assert s["vs_autopilot"]["tilt_all_deg"]["rms"] <= 5.0
    assert s["vs_gps"]["horizontal_m"]["rms"] < 0.7           # 0.77 m without the scales
    assert any("below 20 Hz" in w for w in s["warnings"])
    kns, dr, sigma = tiled_outage_ends(log, cfg, FIRST_OUTAGE_S, s["duration_s"])
    assert len(kns) >= 18
    # 18 of 19 windows won, median 62 m against 300 m, error/sigma rms 0.71 (15 of 19,
    # 157 m and 0.75 without the sideslip model; 12 of 19 and 1.22 without the scales and
    # the sampling error too)
    assert np.mean(kns < dr) >= 0.9, (kns, dr)
    assert np.median(kns) < 100.0
    assert 0.3 <= np.sqrt(np.mean((kns / sigma) ** 2)) <= 1.5, kns / sigma
