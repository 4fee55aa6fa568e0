"""SINS+RVS on small Monte Carlo batches: Table 2 style bounds, the GNSS outage with its
reset, and what the misalignment can and cannot be observed from."""
from dataclasses import replace

import numpy as np
import pytest

from kns_service.nav.filter import FilterConfig
from sim_link.montecarlo import MODE_CODES, run_batch
from sim_link.report import ARCMIN, rvs_table
from sim_link.scenario import load_scenario
from sim_link.trajectory import Segment


def _cut(scn, n_segments, duration_s, **timeline):
    tr = replace(scn.trajectory, segment=scn.trajectory.segment[:n_segments],
                 duration_s=duration_s)
    return replace(scn, trajectory=tr, timeline=replace(scn.timeline, **timeline))


@pytest.mark.slow
def test_full_filter_beats_table2_on_a_short_paper_rvs():
    scn = _cut(load_scenario("paper-rvs"), 14, 770.0)      # 320 s under RVS, two turns
    res = run_batch(scn, FilterConfig(), 24, seed=11)
    tab = rvs_table(res, scn, FilterConfig(), 24, 11, 0.0)
    vel = tab["rows"]["vel_max_mps"]
    assert vel["x"]["std"] <= 0.3 and vel["z"]["std"] <= 0.3 and vel["y"]["std"] <= 0.17
    pct = tab["pos_final_h_sko_pct_of_distance"]
    assert pct["x"] <= 0.2 and pct["z"] <= 0.2
    tau = tab["estimates"]["tau_rvs_s"]
    assert abs(tau["mean"] - 0.4) < 0.02 and tau["std"] < 0.02
    assert tab["estimates"]["gamma_err_arcmin"]["yaw_z"]["std"] < 2.0


@pytest.mark.slow
def test_gnss_outage_modes_reset_and_recovery():
    scn = _cut(load_scenario("rvs-outage"), 14, 800.0,
               gnss_outage=(load_scenario("rvs-outage").timeline.gnss_outage[0],))
    res = run_batch(scn, FilterConfig(), 8, seed=5)
    t, mode = res.t_s, res.mode
    assert np.all(mode[(t > 200) & (t < 449)] == MODE_CODES["gnss"])
    assert np.all(mode[(t > 455) & (t < 749)] == MODE_CODES["rvs"])
    assert np.all(mode[t > 752] == MODE_CODES["gnss"])
    # the Doppler kept the INS consistent: the returning fixes go through the innovation gate
    # (no reset onto them, as in the fusion core), and nothing is taken for spoofing
    assert np.all(res.gnss_resets == 0) and np.all(res.spoof_detections == 0)
    back = np.searchsorted(t, 760.0)                        # 10 s after GNSS returns
    assert np.linalg.norm(res.pos_err_ned_m[back], axis=-1).max() < 5.0
    during = np.linalg.norm(res.pos_err_ned_m[np.searchsorted(t, 749.0), :, :2], axis=-1)
    assert during.max() > 5.0                               # the RVS phase did drift


def _gamma_case(segments, seed=3):
    scn = load_scenario("paper-rvs")
    tr = replace(scn.trajectory, segment=segments, duration_s=420.0, speed_mps=60.0)
    scn = replace(scn, trajectory=tr, timeline=replace(scn.timeline, gnss_on_s=20.0,
                                                       gnss_lost_s=None))
    res = run_batch(scn, FilterConfig(), 8, seed=seed)
    err = (res.gamma_est_rad[-1] - res.gamma_true_rad) / ARCMIN
    sig = np.nanmean(res.gamma_sigma_rad[-1], axis=0) / ARCMIN
    return err, sig


@pytest.mark.slow
def test_misalignment_observability_straight_versus_turns():
    """With GNSS: in S-turns the yaw misalignment converges; straight and level it stays
    confounded with the heading error and the filter says so with its sigma. The roll and
    pitch misalignments act only through the body-down velocity (V sin(aoa), constant in
    coordinated flight): not observable here, and the filter keeps them near the prior."""
    turns = tuple(Segment("turn", bank_deg=30.0, heading_change_deg=d)
                  for d in (90, -180, 180, -180, 180, -90))
    err_t, sig_t = _gamma_case(turns)
    err_s, sig_s = _gamma_case((Segment("cruise", duration_s=400.0),))
    assert np.sqrt(np.mean(err_t[:, 2] ** 2)) < 2.0 and sig_t[2] < 2.0
    assert sig_s[2] > 2.0 * sig_t[2]                        # straight: honestly less known
    assert np.all(np.abs(err_s[:, 2]) < 4 * sig_s[2])
    for sig in (sig_t, sig_s):
        assert sig[0] > 15.0 and sig[1] > 15.0              # roll/pitch: not observed


def test_cramer_rao_bound_of_the_misalignment():
    """The bound of sim_link/observability.py on paper-rvs: yaw misalignment and latency
    are well determined; roll and pitch stay near their 30' prior with a constant angle of
    attack, and the bound falls once the angle of attack varies with speed and load."""
    from sim_link.observability import doppler_crlb
    scn = load_scenario("paper-rvs")
    b = doppler_crlb(scn)
    assert b["gamma_z"] < 2.0 and b["tau_rvs"] < 0.01
    assert b["gamma_x"] > 25.0 and b["gamma_y"] > 25.0          # prior: 30'
    lift = replace(scn, trajectory=replace(scn.trajectory, aoa_ref_speed_mps=60.0))
    b_lift = doppler_crlb(lift)
    assert b_lift["gamma_x"] < 0.8 * b["gamma_x"] and b_lift["gamma_y"] < 0.8 * b["gamma_y"]
    assert b_lift["gamma_x"] > 2.0                               # still far from 2'
    # the bound only adds information: a shorter window is never better
    short = doppler_crlb(scn, t_to_s=600.0)
    assert all(short[k] >= b[k] - 1e-9 for k in b)


def test_lift_balance_angle_of_attack_is_consistent_with_its_rate():
    """aoa_ref_speed_mps: aoa grows at low speed and in turns; the analytic pitch rate
    matches a finite difference of the pitch angle."""
    scn = load_scenario("paper-rvs")
    tr = replace(scn.trajectory, aoa_ref_speed_mps=60.0).build()
    t = np.arange(25.0, 1190.0, 0.37)
    _, _, euler, rate = tr._kinematics(t)
    _, _, e2, _ = tr._kinematics(t + 1e-5)
    _, _, e1, _ = tr._kinematics(t - 1e-5)
    np.testing.assert_allclose(rate[:, 1], (e2[:, 1] - e1[:, 1]) / 2e-5, atol=1e-7)
    v_n = tr.state_at(t).v_n_mps
    aoa = euler[:, 1] + np.arcsin(v_n[:, 2] / np.linalg.norm(v_n, axis=-1))
    speed = np.linalg.norm(v_n, axis=-1)
    fast = np.degrees(aoa[speed > 74.9])
    assert np.degrees(aoa[speed < 50].min()) > 2.5
    assert abs(fast.min() - 2.0 * 4500.0 / (75.0**2 + 900.0)) < 0.05   # level at 75 m/s
    assert fast.max() > 1.15 * fast.min()                              # load factor in turns
