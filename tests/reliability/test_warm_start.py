"""Crash safety: the calibration learnt in flight survives a ``kill -9`` of the daemon, and
the daemon restarted warm-starts from it; a corrupted or foreign file is rejected with a
log line and the daemon starts cold.

GIVEN the paper-rvs vehicle flown 12 s on the ground and 70 s in the air under GNSS, at
x10, by the real daemon (``kns run``) with ``[calibration] path`` and a save every 0.5 s
WHEN the daemon is killed with SIGKILL after the flight (no shutdown of any kind)
THEN the calibration file is there, well formed, with the learnt GNSS latency near the
truth (1.1 s) and its sigma below the configured prior's; a daemon started again with
the same configuration logs the warm start and, once aligned, has the stored values and
sigmas as its priors; a file with one byte changed, and a file of another vehicle_id, are
each rejected with a log line naming why, and that daemon starts cold.
"""
from __future__ import annotations

import json
import signal
import subprocess
import time
from dataclasses import replace

import numpy as np
import pytest

from kns_service.calibration_store import CalibrationStore
from kns_service.config import parse_config_text
from sim_link.loopback_flight import DaemonProcess, LOOPBACK, fly, free_udp_port, loopback_config, to_toml
from sim_link.scenario import load_scenario
from sim_link.trajectory import Segment

pytestmark = pytest.mark.skipif(not LOOPBACK.exists(), reason="config/loopback.toml missing")

SPEEDUP, HOLD_S = 5.0, 12.0               # x5: keeps up on a busy machine


def scenario(motion_s):
    scn = load_scenario("paper-rvs")
    segs = (Segment("accelerate", to_speed_mps=45.0, duration_s=20.0),
            Segment("turn", bank_deg=30.0, heading_change_deg=90.0), Segment("cruise", duration_s=10.0),
            Segment("turn", bank_deg=30.0, heading_change_deg=-90.0), Segment("cruise", duration_s=60.0))
    traj = replace(scn.trajectory, segment=segs, duration_s=motion_s, heading_deg=0.0)
    return replace(scn, name="warm-start", trajectory=traj,
                   timeline=replace(scn.timeline, gnss_on_s=0.0, gnss_lost_s=None))


def overrides(path, vehicle="kns-test-1"):
    return {"fusion": {"alignment": {"static_s": 10.0}},
            "calibration": {"path": str(path), "save_period_s": 0.5, "vehicle_id": vehicle}}


def start_and_stop(workdir, over, wait_for: str, timeout_s=30.0) -> str:
    """Start the daemon (no flight), wait for a log line, SIGTERM it; its log."""
    ports = {k: free_udp_port() for k in ("fc", "imu", "rvs", "gnss")}
    d = DaemonProcess(workdir, loopback_config(ports, over))
    d.start()
    t_end = time.monotonic() + timeout_s
    while wait_for not in d.log() and time.monotonic() < t_end and d.proc.poll() is None:
        time.sleep(0.1)
    rc = d.stop()
    assert rc == 0, d.log()[-2000:]
    return d.log()


def _store(cal, vehicle="kns-test-1") -> CalibrationStore:
    ports = {k: 1 for k in ("fc", "imu", "rvs", "gnss")}
    return CalibrationStore(parse_config_text(to_toml(loopback_config(ports, overrides(cal, vehicle)))), time.time)


def test_sigkill_then_warm_start(tmp_path):
    cal = tmp_path / "calibration.json"
    r = fly(scenario(70.0), tmp_path / "first", speedup=SPEEDUP, hold_s=HOLD_S, overrides=overrides(cal),
            pace_lag_s=1.0, timeout_s=240.0,
            stop_signal=signal.SIGKILL)
    # really killed: no shutdown, no stats file, no shutdown save
    assert r.returncode == -signal.SIGKILL
    assert r.stats == {} and "calibration saved (shutdown)" not in r.log
    doc = json.loads(cal.read_text())
    store = _store(cal)
    assert doc["identity"] == store.identity and store.load() is not None
    stored = doc["calibration"]
    assert set(stored) >= {"bg", "ba", "tau_gnss", "gamma", "tau_rvs", "k_rvs"}
    truth_tau = r.emulator.scenario.gnss.vel_latency_s
    assert abs(stored["tau_gnss"]["value"][0] - truth_tau) < 0.05, (stored["tau_gnss"], truth_tau)
    prior_sigma = store_cfg_prior_tau()
    assert stored["tau_gnss"]["sigma"][0] < prior_sigma / 3
    assert not list(tmp_path.glob(".calibration.json.tmp-*"))         # nothing half-written left

    # restarted with the same configuration: warm start, the stored values as priors
    r = fly(scenario(8.0), tmp_path / "second", speedup=SPEEDUP, hold_s=HOLD_S, overrides=overrides(cal),
            pace_lag_s=1.0, timeout_s=240.0)
    assert r.returncode == 0, r.log[-2000:]
    assert f"calibration: warm start from {cal}" in r.log
    assert "warm start (bg ba tau_gnss gamma tau_rvs k_rvs)" in r.log      # applied at alignment
    assert r.stats["warm_started"] == ["bg", "ba", "tau_gnss", "gamma", "tau_rvs", "k_rvs"]
    assert r.stats["calibration"]["loaded"] and r.stats["calibration"]["saves"] >= 1
    # 8 s in the air later the estimates are still those priors, as tightly held
    again = json.loads(cal.read_text())["calibration"]
    for block in ("bg", "tau_gnss", "gamma"):
        v0, s0 = np.array(stored[block]["value"]), np.array(stored[block]["sigma"])
        v1, s1 = np.array(again[block]["value"]), np.array(again[block]["sigma"])
        assert np.all(np.abs(v1 - v0) < 3 * s0 + 1e-12), block
        assert np.all(s1 <= s0 * 1.01 + 1e-12), block


def store_cfg_prior_tau() -> float:
    cfg = parse_config_text(to_toml(loopback_config({k: 1 for k in ("fc", "imu", "rvs", "gnss")})))
    return cfg.fusion.filter.initial.tau_gnss_s


@pytest.mark.parametrize("how", ["corrupted", "foreign"])
def test_bad_file_is_rejected_and_the_daemon_starts_cold(tmp_path, how):
    bad = tmp_path / "calibration.json"
    assert _store(bad).save({"tau_gnss": {"value": [1.1], "sigma": [0.01]},
                             "bg": {"value": [1e-6, -2e-6, 3e-7], "sigma": [1e-7] * 3}}, 100.0, "gnss")
    vehicle = "kns-test-1"
    if how == "corrupted":
        data = bytearray(bad.read_bytes())
        i = data.index(b"1.1")                                # a stored value: 1.1 -> 1.7
        data[i + 2] = ord("7")
        bad.write_bytes(bytes(data))
    else:
        vehicle = "another-vehicle"
    log = start_and_stop(tmp_path, overrides(bad, vehicle), "warm-up:")
    why = "checksum mismatch (corrupted)" if how == "corrupted" else "belongs to another vehicle"
    assert f"calibration: {bad} rejected: {why}" in log and "cold start" in log
    assert "warm start from" not in log
