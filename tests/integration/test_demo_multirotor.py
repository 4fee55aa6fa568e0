"""`kns demo` with the multirotor scenario: the real daemon and the emulator on loopback.

GIVEN config/scenarios/multirotor.toml (a MEMS quadcopter with rotor drag in wind, GNSS
out for the last 30 s), whose daemon_config is config/loopback-multirotor.toml (the drag
model on),
WHEN `kns demo --scenario multirotor` flies it at x10 (about 20 s),
THEN it exits 0 with the flight completed and scored. The daemon fused the drag model and
its log names it as the aid of the inertial mode. GLOBAL_POSITION_INT stays within a few
metres of truth with GNSS. At the end of the outage it is within 20 m: 9 m measured;
free inertial flight drifts about 20-30 m on such flights (tests/scenario/test_drag_sim.py).
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.xdist_group("loopback-demo-ports")        # the fixed ports of the loopback configs
def test_demo_flies_the_multirotor_with_rotor_drag(tmp_path, demo_ports_free):
    run = subprocess.run(
        [sys.executable, "-m", "kns_service.cli", "demo", "--scenario", "multirotor",
         "--out", str(tmp_path)],
        cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert "loopback-multirotor.toml" in run.stdout             # the scenario's daemon_config
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["completed"]
    stats = json.loads((tmp_path / "daemon_stats.json").read_text())
    assert stats["core"]["drag"] > 300, stats["core"]
    assert "rotor-drag aided while airborne" in (tmp_path / "daemon.log").read_text()
    gp = report["scores"]["global_position_int"]["by_mode"]
    assert gp["gnss"]["pos_h_m"]["max"] < 6.0, gp["gnss"]["pos_h_m"]        # measured 3.3
    assert gp["inertial"]["pos_h_m"]["final"] < 20.0, gp["inertial"]["pos_h_m"]  # 9.3


def test_montecarlo_refuses_the_multirotor_scenario(tmp_path, capsys):
    """The batched bench has no rotor-drag model: it says so instead of running a
    multirotor without it."""
    from kns_service.cli import main
    rc = main(["montecarlo", "--scenario", "multirotor", "--runs", "2", "--out", str(tmp_path)])
    assert rc == 2
    assert "no rotor-drag model" in capsys.readouterr().err
