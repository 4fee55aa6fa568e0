"""`kns demo` judges the daemon's solution: PASS with its figures, or one line of why not."""
from __future__ import annotations

from kns_service.commands.demo import verdict

BOUNDS = {"max_rms_h_m": 30.0, "max_nees": 10.0}


def report(rms, nees, n=1000, completed=True):
    return {"completed": completed, "scores": {"odometry": {"all": {
        "pos_h_m": {"rms": rms, "max": 2 * rms, "n": n}, "nees_pos_mean": nees}}}}


def test_pass_names_its_figures():
    ok, line = verdict(report(2.7, 2.26), **BOUNDS)
    assert ok and line == ("ODOMETRY horizontal RMS 2.7 m (bound 30 m), mean position NEES 2.26 "
                           "(bound 10), 1000 scored")


def test_confidently_wrong_fails_even_when_accurate_enough():
    ok, line = verdict(report(5.0, 1.9e7), **BOUNDS)
    assert not ok and line.startswith("the daemon's covariance understates its error (mean "
                                      "position NEES 19000000.0 > 10)")


def test_far_off_fails_and_so_do_missing_outputs():
    ok, line = verdict(report(42_000.0, 2.0), **BOUNDS)
    assert not ok and line.startswith("horizontal RMS error 42000.0 m exceeds 30 m")
    assert verdict(report(1.0, 2.0, n=0), **BOUNDS) == (False, "no ODOMETRY from the daemon was scored")
    assert verdict({"completed": True}, **BOUNDS) == (False, "no ODOMETRY from the daemon was scored")
    assert verdict(report(1.0, 2.0, completed=False), **BOUNDS) == (False, "the flight did not complete")
