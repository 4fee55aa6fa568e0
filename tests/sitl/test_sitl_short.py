"""ArduCopter SITL in the loop, the short flight (issue 17; the full box: ``make sitl``).

The real autopilot (``../shared/sitl/arducopter``) and the real daemon (``kns run
--config config/ardupilot-sitl.toml``) in a private network namespace, MAVLink over real
UDP on its loopback: EKF3 on KNS's ODOMETRY, take-off to 10 m, one 60 m leg at 6 m/s,
land. Skipped, saying why, when the binary or ``unshare --net`` is not available here.
Bounded: the flight is killed after ``TIMEOUT_S``.
"""
import json
import os
import subprocess
import sys

import pytest

from sim_link.sitl import ROOT, netns_problem

TIMEOUT_S = 300.0

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("sitl")]


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    problem = netns_problem()
    if problem:
        pytest.skip(f"ArduCopter SITL: {problem}")
    out = tmp_path_factory.mktemp("sitl")
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    try:
        r = subprocess.run([sys.executable, "-m", "sim_link.sitl", "--out", str(out),
                            "--variant", "odometry", "--short", "--require"],
                           cwd=ROOT, env=env, capture_output=True, text=True, timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"the SITL flight took more than {TIMEOUT_S:.0f} s: {exc.stdout!r}")
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    res = json.loads((out / "result.json").read_text())
    return res["flights"]["odometry"], res["table"]


def test_ekf3_flies_on_kns_odometry(flight):
    # GIVEN EKF3 on KNS's ODOMETRY (VISO_TYPE 1, EK3_SRC1_POSXY/VELXY/VELZ 6)
    f, table = flight
    # THEN ArduPilot took it as its external navigation, and the flight was completed
    assert f["error"] is None, f["error"]
    assert f["ext_nav_accepted"], f["statustext"]
    assert f["box_completed"] and not f["failsafe"], f["statustext"]
    # AND EKF3's position, from KNS, is within a metre of SITL's truth in flight
    ekf = table["EKF3 on KNS's ODOMETRY"]
    assert ekf["with_gnss_horiz_rms_m"] is not None and ekf["with_gnss_horiz_rms_m"] <= 1.0, ekf


def test_kns_own_solution_with_gnss(flight):
    f, table = flight
    own = table["KNS's own (EKF3 on its ODOMETRY)"]
    assert f["estimates"]["kns"]["with_gnss"]["n"] >= 50          # 10 Hz over the leg
    assert own["with_gnss_horiz_rms_m"] <= 1.0, own
    assert abs(own["with_gnss_vert_bias_m"]) <= 1.0, own


def test_nominal_flight_logs_no_warning(flight):
    f, _ = flight
    assert f["kns"]["warnings"] == []
    assert f["kns"]["daemon_rc"] == 0
    # its ODOMETRY reached the ground station through ArduPilot at its 30 Hz
    assert f["kns"]["odometry_hz_at_gcs"] >= 20.0, f["kns"]
    # and no discontinuity once armed (the GNSS acquisition's reset comes before)
    assert f["kns"]["odometry_resets_after_arming"] == 0, f["kns"]["odometry_reset_counters"]
