"""GNSS threats in the simulated receiver: a spoofer's position and velocity agree, the
drag-off respects its rate and acceleration, meaconing reports the past, jamming grows
then loses the fix, and the receiver recovers after each."""
from dataclasses import replace

import numpy as np
import pytest

from kns_service.nav import earth
from sim_link.scenario import load_scenario
from sim_link.sensors import GnssErrorConfig, GnssErrorModel
from sim_link.sensors.spoofer import GnssThreat

QUIET = GnssErrorConfig(pos_sys_h_2sigma_m=0.0, pos_sys_v_2sigma_m=0.0, pos_rand_2sigma_m=0.0,
                        vel_sys_2sigma_mps=0.0, vel_white_2sigma_mps=0.0, vel_latency_s=0.0,
                        sigma_report_variation=0.0)


@pytest.fixture(scope="module")
def traj():
    return load_scenario("paper-rvs").trajectory.build()


def _measure(traj, threat, t, cfg=QUIET):
    return GnssErrorModel(cfg, 1, np.random.default_rng(0)).measure(traj, t, (threat,))


@pytest.mark.parametrize("rate, az", [(0.05, 0.0), (0.5, 135.0), (5.0, -60.0)])
def test_drag_off_velocity_is_the_rate_of_its_position_offset(rate, az):
    th = GnssThreat(kind="drag_off", start_s=100.0, rate_mps=rate, azimuth_deg=az)
    t = np.arange(90.0, 200.0, 0.01)
    d, v = th.offset(t)
    assert np.allclose(np.gradient(d, t, axis=0), v, atol=0.5 * 0.01 + 1e-9)
    accel = np.abs(np.diff(np.linalg.norm(v, axis=1))) / 0.01
    assert accel.max() <= 0.5 + 1e-9                       # reached with <= 0.5 m/s^2
    assert np.allclose(np.linalg.norm(v[-1]), rate)
    assert np.all(d[t < 100.0] == 0.0)
    u = d[-1] / np.linalg.norm(d[-1])
    assert np.allclose(u[:2], [np.cos(np.radians(az)), np.sin(np.radians(az))])


def test_vertical_drag_off_moves_the_reported_height_up(traj):
    th = GnssThreat(kind="drag_off", start_s=50.0, rate_mps=1.0, vertical=True)
    t = np.array([40.0, 200.0])
    clean = GnssErrorModel(QUIET, 1, np.random.default_rng(0)).measure(traj, t)
    gb = _measure(traj, th, t)
    d, v = th.offset(t)
    assert gb.h_m[0, 0] == pytest.approx(clean.h_m[0, 0])
    assert gb.h_m[1, 0] - clean.h_m[1, 0] == pytest.approx(-d[1, 2]) and d[1, 2] < -100.0
    assert gb.v_n_mps[1, 0, 2] - clean.v_n_mps[1, 0, 2] == pytest.approx(-1.0)


def test_jump_and_recovery(traj):
    th = GnssThreat(kind="jump", start_s=100.0, duration_s=50.0, offset_ned_m=(30.0, 40.0, 0.0))
    t = np.array([99.0, 100.0, 149.0, 150.0])
    clean = GnssErrorModel(QUIET, 1, np.random.default_rng(0)).measure(traj, t)
    gb = _measure(traj, th, t)
    e = earth.position_error_ned_m(gb.lat_rad[:, 0], gb.lon_rad[:, 0], gb.h_m[:, 0],
                                   clean.lat_rad[:, 0], clean.lon_rad[:, 0], clean.h_m[:, 0])
    assert np.allclose(np.linalg.norm(e, axis=1), [0.0, 50.0, 50.0, 0.0], atol=1e-3)
    assert np.allclose(gb.v_n_mps, clean.v_n_mps)             # consistent: velocity unchanged


@pytest.mark.parametrize("kind", ["meaconing", "time"])
def test_meaconing_and_time_report_the_solution_of_the_past(traj, kind):
    th = GnssThreat(kind=kind, start_s=200.0, delay_s=3.0, rate_mps=0.0)
    t = np.array([150.0, 250.0, 300.0])
    gb = _measure(traj, th, t)
    past = GnssErrorModel(QUIET, 1, np.random.default_rng(0)).measure(traj, np.array(
        [150.0, 247.0, 297.0]))
    assert np.allclose(gb.lat_rad, past.lat_rad) and np.allclose(gb.lon_rad, past.lon_rad)
    assert np.allclose(gb.v_n_mps, past.v_n_mps)
    assert np.allclose(gb.t_s, t)                                 # stamped now


def test_jamming_grows_then_loses_the_fix_then_recovers(traj):
    th = GnssThreat(kind="jamming", start_s=100.0, duration_s=60.0, ramp_s=20.0, jam_factor=20.0)
    t = np.array([90.0, 105.0, 119.0, 125.0, 159.0, 161.0])
    cfg = load_scenario("paper-rvs").gnss
    gb = _measure(traj, th, t, cfg)
    nominal = _measure(traj, replace(th, start_s=1e6), t, cfg)
    ratio = gb.sigma_h_m[:, 0] / nominal.sigma_h_m[:, 0]
    assert ratio[0] == pytest.approx(1.0) and 1.0 < ratio[1] < ratio[2] <= 20.0
    assert list(gb.valid[:, 0]) == [True, True, True, False, False, True]
    assert ratio[5] == pytest.approx(1.0)


def test_a_scenario_scripts_threats():
    from kns_service.configschema import ConfigError, build
    from sim_link.scenario import Timeline
    tl = build(Timeline, {"gnss_threat": [{"kind": "drag_off", "start_s": 300.0,
                                           "rate_mps": 0.5}]})
    assert tl.gnss_threat[0].rate_mps == 0.5
    with pytest.raises(ConfigError, match="accel_mps2"):
        build(Timeline, {"gnss_threat": [{"kind": "drag_off", "start_s": 1.0,
                                          "accel_mps2": 2.0}]})
