"""Truth trajectories: consistency of the flight plan, kinematics and increments."""
import numpy as np
import pytest

from kns_service.configschema import ConfigError
from kns_service.nav import earth
from sim_link.scenario import load_scenario, scenario_names
from sim_link.trajectory import Segment, Trajectory


def test_shipped_scenarios_meet_spec(paper_gnss_trajectory):
    assert {"paper-gnss", "paper-rvs"} <= set(scenario_names())
    tr = paper_gnss_trajectory
    assert tr.duration_s >= 1200
    st = tr.state_at(np.arange(0, tr.duration_s, 0.5))
    speed = np.linalg.norm(st.v_n_mps, axis=-1)
    cruise = st.t_s > 100
    assert 40 <= speed[cruise].min() and speed.max() <= 80
    turns = [s for s in tr.segment_times if s[0] == "turn"]
    assert len(turns) >= 3
    assert st.h_m.max() - st.h_m.min() > 500
    rvs = load_scenario("paper-rvs")
    assert rvs.trajectory.duration_s - rvs.timeline.gnss_lost_s >= 600


def test_turn_reaches_bank_and_heading():
    tr = Trajectory([Segment("turn", bank_deg=30.0, heading_change_deg=90.0)], 50.0, 10.0,
                    500.0, heading_deg=0.0, speed_mps=60.0, duration_s=60.0)
    st = tr.state_at(np.linspace(0, 60, 601))
    assert np.isclose(np.degrees(st.euler_rad[:, 0]).max(), 30.0, atol=0.01)
    assert np.isclose(np.degrees(st.euler_rad[-1, 2]), 90.0, atol=1e-6)


def test_velocity_derivative_and_position_consistent(paper_gnss_trajectory):
    tr = paper_gnss_trajectory
    t = np.linspace(5, 1200, 50)
    h = 1e-3
    a_fd = (tr.state_at(t + h).v_n_mps - tr.state_at(t - h).v_n_mps) / (2 * h)
    assert np.allclose(a_fd, tr.state_at(t).a_n_mps2, atol=1e-5)
    s0, s1 = tr.state_at(t - h), tr.state_at(t + h)
    lat_dot, lon_dot, h_dot = earth.lla_rates(tr.state_at(t).lat_rad, tr.state_at(t).h_m,
                                              tr.state_at(t).v_n_mps)
    assert np.allclose((s1.lat_rad - s0.lat_rad) / (2 * h), lat_dot, rtol=1e-6, atol=1e-12)
    assert np.allclose((s1.h_m - s0.h_m) / (2 * h), h_dot, atol=1e-6)


def test_specific_force_at_rest_is_minus_gravity():
    tr = Trajectory([Segment("hold", duration_s=10.0)], 56.3, 44.0, 150.0, heading_deg=30.0)
    st = tr.state_at(np.array([5.0]))
    f_n = st.C_nb[0] @ st.f_b_mps2[0]
    assert np.allclose(f_n, [0, 0, -earth.gravity_mps2(st.lat_rad[0], 150.0)], atol=1e-12)
    assert np.isclose(np.linalg.norm(st.omega_ib_b_radps[0]), earth.OMEGA_IE_RADPS)


def test_increments_are_integrals_of_rates(paper_gnss_trajectory):
    t, dth, dv = paper_gnss_trajectory.imu_increments(100.0, t_end_s=200.0)
    k = np.array([100, 5000, 15100, 19999])
    fine = np.linspace(0, 1, 2001)
    for i in k:
        st = paper_gnss_trajectory.state_at(t[i] + fine * 0.01)
        assert np.allclose(np.trapezoid(st.omega_ib_b_radps, dx=0.01 / 2000, axis=0), dth[i],
                           atol=1e-12)
        assert np.allclose(np.trapezoid(st.f_b_mps2, dx=0.01 / 2000, axis=0), dv[i], atol=1e-9)


def test_bad_flight_plan_is_rejected_with_key_path(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('name = "x"\n[trajectory]\n[[trajectory.segment]]\nkind = "loop"\n')
    with pytest.raises(ConfigError, match=r"trajectory\.segment\[0\]\.kind.*one of"):
        load_scenario(str(p))
    p.write_text('name = "x"\n[trajectory]\nspeed_mps = "fast"\n')
    with pytest.raises(ConfigError, match=r"trajectory\.speed_mps.*number"):
        load_scenario(str(p))
    p.write_text('name = "x"\n[timeline]\nimu_rate = 100\n')
    with pytest.raises(ConfigError, match=r"timeline\.imu_rate.*unknown"):
        load_scenario(str(p))
    with pytest.raises(ConfigError, match="unknown scenario"):
        load_scenario("no-such-scenario")


def test_multirotor_plan_in_a_scenario_and_its_ground_hold():
    """config/scenarios/multirotor.toml builds the multirotor truth; leading hold segments
    (the emulator's ground hold) delay its plan; other segments are refused by name."""
    from dataclasses import replace

    from sim_link.emulator import ground_hold
    from sim_link.multirotor import MultirotorTrajectory
    scn = load_scenario("multirotor")
    tr = scn.trajectory.build()
    assert isinstance(tr, MultirotorTrajectory) and tr.duration_s == scn.trajectory.duration_s
    held = ground_hold(scn, 15.0).trajectory.build()
    t = np.array([2.0, 10.0, 30.0])
    assert np.allclose(held.state_at(t + 15.0).v_n_mps, tr.state_at(t).v_n_mps, atol=1e-9)
    assert np.allclose(held.state_at(np.array([10.0])).v_n_mps, 0.0)
    with pytest.raises(ValueError, match="only 'hold' segments"):
        replace(scn.trajectory, segment=(Segment("turn"),))
