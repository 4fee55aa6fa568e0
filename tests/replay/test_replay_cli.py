"""``kns replay``: GIVEN a real DataFlash log (a short window with one GNSS outage), a KNS
recording and bad arguments, WHEN the command runs, THEN it writes the solution CSV, the
comparison CSVs, small PNG plots and a strict-JSON summary; recordings go to the daemon's
replay; bad input is a clear error, not a traceback. The shipped IMU profiles load."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from kns_service.cli import main
from kns_service.fusion import NavSolution
from kns_service.logreplay import load_fusion_config, profile_names

LOGS = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "logs"
LOG_344 = LOGS / "arducopter-3.4.4-log0036.bin"


@pytest.mark.skipif(not LOG_344.exists(), reason="shared DataFlash log not present")
def test_replay_command_writes_everything(tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["replay", str(LOG_344), "--profile", "consumer-mems", "--window", "0:105",
               "--gnss-outage", "70:30", "--out", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "outage 70+30 s: horizontal drift KNS" in printed
    summary = json.loads((out / "summary.json").read_text())   # strict JSON: no NaN
    assert summary["reached_end"] and summary["window_s"] == [0.0, 105.0]
    for name in summary["files"]:
        assert (out / name).exists(), name
    pngs = sorted(out.glob("*.png"))
    assert {p.name for p in pngs} == {"track.png", "position_vs_gps.png", "velocity_vs_gps.png",
                                      "attitude_vs_autopilot.png", "outages.png"}
    assert all(p.stat().st_size < 200_000 for p in pngs)
    o = summary["gnss_outages"][0]
    assert o["kns_drift_h_m"] < o["dr_drift_h_m"]
    header = (out / "kns_solution.csv").read_text().splitlines()[0].split(",")
    assert header[:6] == ["t_s", "t_log_s", "mode", "lat_deg", "lon_deg", "h_m"]
    rows = np.genfromtxt(out / "compare_gps.csv", delimiter=",", names=True)
    assert len(rows) > 300 and np.nanmax(np.abs(rows["d_n_m"][rows["settled"] == 1])) < 2.0
    drift = np.genfromtxt(out / "outage_drift.csv", delimiter=",", names=True)
    assert drift["dead_reckoning_h_m"][-1] == pytest.approx(o["dr_drift_h_m"], rel=1e-3)


def test_recordings_go_to_the_daemon_replay(tmp_path, monkeypatch, capsys):
    import kns_service.replay as daemon_replay
    rec = tmp_path / "kns-20250101T000000Z-0123456789ab-0000.knsrec"
    rec.write_bytes(b"KNSREC\x00\x01")
    sol = NavSolution(t_s=1.0, mode="gnss", valid=True, lat_rad=0.9, lon_rad=0.7, h_m=100.0,
                      v_n_mps=(1.0, 2.0, 0.0), q_nb=(1.0, 0.0, 0.0, 0.0),
                      euler_rad=(0.0, 0.0, 0.5), omega_b_radps=(0.0, 0.0, 0.0),
                      cov_pos_ned_m2=np.eye(3), cov_vel_ned_m2ps2=np.eye(3),
                      cov_att_rad2=np.eye(3), reset_counter=1, quality=90, tau_gnss_s=0.2)
    calls = []

    def fake(path, config=None):
        calls.append(Path(path))
        return daemon_replay.ReplayResult(solutions=[sol], recorded=[sol], chunks=3)

    monkeypatch.setattr(daemon_replay, "replay_session", fake)
    out = tmp_path / "out"
    assert main(["replay", str(rec), "--out", str(out)]) == 0
    assert calls == [rec]
    s = json.loads((out / "summary.json").read_text())
    assert s["identical"] and s["solutions"] == 1
    row = (out / "solutions.csv").read_text().splitlines()[1].split(",")
    assert float(row[3]) == pytest.approx(math.degrees(0.9))
    assert "identical to the recording: True" in capsys.readouterr().out


def test_bad_arguments_are_clear_errors(tmp_path, capsys):
    assert main(["replay", str(tmp_path / "flight.csv"), "--out", str(tmp_path)]) == 2
    assert "not a flight log" in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "missing.bin"), "--out", str(tmp_path)]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["replay", str(LOG_344), "--gnss-outage", "60-30", "--out", str(tmp_path)]) == 2
    assert "START:DURATION" in capsys.readouterr().err
    assert main(["replay", str(LOG_344), "--profile", "tactical", "--config",
                 str(tmp_path / "x.toml"), "--out", str(tmp_path)]) == 2
    assert main(["replay", str(LOG_344), "--profile", "no-such", "--out", str(tmp_path)]) == 2
    assert "unknown IMU profile" in capsys.readouterr().err


def test_profiles_load_and_are_ordered_by_grade():
    assert set(profile_names()) >= {"consumer-mems", "tactical", "navigation"}
    m = {n: load_fusion_config(n).filter.model for n in ("consumer-mems", "tactical", "navigation")}
    for key in ("arw_rad_per_sqrt_s", "vrw_mps_per_sqrt_s", "gyro_bias_sigma_radps",
                "accel_bias_sigma_mps2"):
        assert getattr(m["consumer-mems"], key) > getattr(m["tactical"], key) > \
            getattr(m["navigation"], key), key
    assert load_fusion_config("consumer-mems").filter.gnss_vel_latency_s == pytest.approx(0.2)


def test_daemon_config_fusion_table_is_accepted(tmp_path):
    p = tmp_path / "kns.toml"
    p.write_text('[[input]]\nname = "fc"\nurl = "udp:127.0.0.1:14550"\n\n'
                 '[fusion]\nimu_rate_hz = 50.0\n[fusion.alignment]\nstatic_s = 5.0\n')
    cfg = load_fusion_config(p)
    assert cfg.imu_rate_hz == 50.0 and cfg.alignment.static_s == 5.0
