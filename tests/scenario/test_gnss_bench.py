"""Small-scale SINS+GNSS Monte Carlo: bounds loose enough to be stable on 24 runs, tight
enough that a broken filter fails them; the innovation gate against a 50 m jump."""
from dataclasses import replace

import numpy as np
import pytest

from kns_service.nav.filter import FilterConfig
from sim_link.montecarlo import run_batch
from sim_link.report import gnss_table
from sim_link.scenario import GnssFault, load_scenario

RUNS = 24


def _short(scn, n_segments=7, duration_s=420.0, **timeline):
    tr = replace(scn.trajectory, segment=scn.trajectory.segment[:n_segments],
                 duration_s=duration_s)
    return replace(scn, trajectory=tr, timeline=replace(scn.timeline, **timeline))


@pytest.fixture(scope="module")
def full_short():
    scn = _short(load_scenario("paper-gnss"))
    res = run_batch(scn, FilterConfig(), RUNS, seed=7)
    return scn, res, gnss_table(res, scn, FilterConfig(), RUNS, 7, 0.0)


@pytest.mark.slow
def test_errors_at_gnss_on_reproduce_table1_first_row(full_short):
    _, _, tab = full_short
    row = tab["rows"]["pos_at_gnss_on_m"]
    for ax, paper in zip("xyz", (165.5, 40.3, 295.3)):
        assert abs(row[ax]["std"] - paper) / paper < 0.35, (ax, row[ax])


@pytest.mark.slow
def test_full_filter_beats_the_paper_on_24_runs(full_short):
    _, res, tab = full_short
    row = tab["rows"]["pos_max_m"]
    assert row["x"]["std"] < 3.4 and row["z"]["std"] < 4.4
    assert row["y"]["std"] < 12.1
    assert abs(row["x"]["mean"]) < 1.5 and abs(row["z"]["mean"]) < 1.5
    tau = tab["estimates"]["tau_gnss_s"]
    assert abs(tau["mean"] - 1.1) < 0.05 and tau["std"] < 0.05
    # position NEES averaged over runs and the window near its 3 degrees of freedom
    assert 1.5 < np.nanmean(res.nees["pos"][res.t_s > 200]) < 6.0


@pytest.mark.slow
def test_gate_rejects_a_50m_gnss_jump_and_counts_it():
    base = load_scenario("paper-gnss")
    scn = _short(base, n_segments=6, duration_s=300.0,
                 gnss_fault=(GnssFault(250.0, 1.0, (50.0, 0.0, 0.0)),))
    res = run_batch(scn, FilterConfig(), 8, seed=3)
    assert np.all(res.rejected_by["gnss_pos"] == 1)
    assert np.all(res.rejected_by["gnss_vel"] == 0)
    i = np.searchsorted(res.t_s, 252.0)
    assert np.abs(res.pos_err_ned_m[i, :, :2]).max() < 5.0      # the jump did not get in


@pytest.mark.slow
def test_datasheet_belief_makes_the_velocity_covariance_consistent(full_short):
    """With the IMU datasheet (in-run drift apart from the turn-on bias) the velocity
    NEES sits at its 3 degrees of freedom; the generic belief lets the biases wander far
    faster than this IMU's and overstates the velocity covariance. Attitude and position
    stay near 3 too."""
    from kns_service.commands.montecarlo import filter_configs
    scn, res_default, _ = full_short
    fcfg = filter_configs("full", scn)[0]
    res = run_batch(scn, fcfg, RUNS, seed=7)
    w = res.t_s > 200
    nees_ds = np.nanmean(res.nees["vel"][w])
    nees_default = np.nanmean(res_default.nees["vel"][w])
    assert 2.6 < nees_ds < 3.5, nees_ds
    assert nees_default < 0.95 * nees_ds, (nees_default, nees_ds)
    np.testing.assert_allclose(np.nanmean(res.nees["pos"][w]), 3.0, rtol=0.25)
    assert 2.2 < np.nanmean(res.nees["att"][w]) < 3.8      # with the misalignment states
