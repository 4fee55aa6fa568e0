"""The spoofing monitor alone: its pull statistic is chi-square(2) on white innovations and
stays quiet at its false-alarm level, finds a level-frame velocity pull, refuses runs of
gated fixes only with an independent aid, re-admits GNSS after it agrees long enough, and
puts back the Doppler calibration of a detection's onset."""
import re

import numpy as np

from kns_service.aiding.spoofing import SpoofConfig, SpoofMonitor
from kns_service.nav.filter import FilterConfig, NavFilter
from kns_service.nav.strapdown import NavState

SIGMA = 0.27                 # Doppler 1-sigma at 60 m/s, m/s
RATE_HZ = 10.0


def _feed(mon, rng, t_s, bias, gnss_fused=True):
    B = mon.B
    S = np.broadcast_to(np.eye(2) * SIGMA**2, (B, 2, 2))
    dv = rng.standard_normal((B, 2)) * SIGMA + bias
    mon.velocity_aid("doppler", t_s, dv, S, np.ones(B, bool), np.full(B, gnss_fused))


def test_pull_statistic_is_chi_square_2_and_quiet_on_white_innovations():
    mon = SpoofMonitor(SpoofConfig(arm_after_s=0.0), 200)
    rng = np.random.default_rng(1)
    mon.gnss_acquired(0.0, np.ones(200, bool))
    g = []
    for k in range(1, 3000):                            # 300 s at 10 Hz
        _feed(mon, rng, k / RATE_HZ, 0.0)
        if k > 600:
            g.append(mon._pulls["doppler"].g())
    g = np.concatenate(g)
    assert 1.8 < g.mean() < 2.2                         # chi-square(2) has mean 2
    assert abs(np.mean(g > 5.99) - 0.05) < 0.01         # and its 95 % quantile 5.99
    assert not mon.suspected.any()                      # 48 000 s of tests at p = 2e-6


def test_a_level_frame_pull_is_found_with_its_direction_and_onset():
    cfg = SpoofConfig(arm_after_s=0.0)
    mon = SpoofMonitor(cfg, 20)
    rng = np.random.default_rng(2)
    mon.gnss_acquired(0.0, np.ones(20, bool))
    for k in range(1, 1800):
        t = k / RATE_HZ
        _feed(mon, rng, t, np.array([0.0, 0.1]) if t >= 100.0 else 0.0)
    assert mon.suspected.all()
    delay = mon.detected_s - 100.0
    # 0.1 m/s is 0.37 sigma of one sample: about a window and a half to rise out of the noise
    assert (delay > 0).all() and np.median(delay) < 40.0 and delay.max() < 90.0
    assert np.median(np.abs(mon.onset_s - 100.0)) < 20.0
    az = np.array([float(re.search(r"towards (\d+) deg", e).group(1)) for e in mon.evidence])
    assert np.all(np.abs(az - 90.0) < 25.0), mon.evidence


def test_no_pull_test_while_gnss_is_not_fused_or_before_it_is_armed():
    mon = SpoofMonitor(SpoofConfig(arm_after_s=60.0), 5)
    rng = np.random.default_rng(3)
    mon.gnss_acquired(0.0, np.ones(5, bool))
    for k in range(1, 590):                              # armed only from 60 s
        _feed(mon, rng, k / RATE_HZ, 1.0)
    assert not mon.suspected.any()
    for k in range(600, 1200):                           # GNSS not fused: nothing to pull
        _feed(mon, rng, k / RATE_HZ, 1.0, gnss_fused=False)
    assert not mon.suspected.any()


def test_refused_fixes_need_a_precise_independent_aid():
    mon = SpoofMonitor(SpoofConfig(), 4)
    first = np.array([10.0, 10.0, 10.0, 10.0])
    mon.refused_fixes(13.0, first, np.array([True, True, False, True]),
                      ["Doppler velocity", None, "Doppler velocity", "rotor-drag velocity"])
    # the rotor drag (about 5 m/s per window, its wind absorbing offsets) is no witness
    assert list(mon.suspected) == [True, False, False, False]
    assert mon.onset_s[0] == 10.0 and "Doppler velocity confirms the INS" in mon.evidence[0]


S_GNSS = np.eye(2)[None] * 0.05**2          # a refused fix's velocity innovation covariance


def test_gnss_is_readmitted_only_after_agreeing_without_a_break():
    mon = SpoofMonitor(SpoofConfig(readmit_s=30.0), 1)
    mon.refused_fixes(0.0, np.array([0.0]), np.array([True]), ["Doppler velocity"])
    everyone, still = np.array([True]), np.zeros((1, 2))
    for t in range(1, 25):
        assert not mon.gnss_agreement(float(t), np.array([True]), everyone, still, S_GNSS).any()
    mon.gnss_agreement(25.0, np.array([False]), everyone, still, S_GNSS)    # a break
    back = [bool(mon.gnss_agreement(float(t), np.array([True]), everyone, still, S_GNSS)[0])
            for t in range(26, 60)]
    assert back.index(True) == 30                                  # 26 + 30 s = 56 s
    assert not mon.suspected[0] and mon.readmissions[0] == 1


def test_a_slow_drag_inside_the_gates_is_not_readmitted():
    mon = SpoofMonitor(SpoofConfig(readmit_s=30.0), 1)
    mon.refused_fixes(0.0, np.array([0.0]), np.array([True]), ["Doppler velocity"])
    rng = np.random.default_rng(4)
    for t in range(1, 300):                  # 0.1 m/s east: 2 sigma a fix, inside any gate
        dv = np.array([[0.0, 0.1]]) + 0.05 * rng.standard_normal((1, 2))
        mon.gnss_agreement(float(t), np.array([True]), np.array([True]), dv, S_GNSS)
    assert mon.suspected[0] and mon.readmissions[0] == 0


def test_a_detection_puts_back_the_doppler_calibration_of_its_onset():
    # GIVEN a filter whose Doppler misalignment was 0.01 rad until 10 s, then pulled by a
    # spoof below the gates (0.1 mrad/s), the monitor keeping its history
    nav = NavState.broadcast(NavState(np.radians(56.3), np.radians(44.0), 200.0,
                                      np.array([45.0, 0.0, 0.0]), np.array([1.0, 0, 0, 0])), 3)
    filt = NavFilter(FilterConfig(), nav, 0.01)
    gamma = filt.layout["gamma"]
    filt.P[:, gamma.start, 0] = filt.P[:, 0, gamma.start] = 1e-3     # learnt correlations
    mon = SpoofMonitor(SpoofConfig(arm_after_s=0.0), 3)
    for k in range(400):
        t = k / RATE_HZ
        filt.est.extra["gamma"][:] = 0.01 + 1e-4 * max(t - 10.0, 0.0)
        mon.calibration(filt, t)
    var_before = filt.P[1, gamma, gamma].copy()
    # WHEN realization 1 is found spoofed, the first refused fix at 10 s
    mon.refused_fixes(40.0, np.full(3, 10.0), np.array([False, True, False]),
                      [None, "Doppler velocity", None])
    mon.calibration(filt, 40.1)
    # THEN its calibration is that of the onset, decoupled, no more certain than before;
    # the others keep theirs
    g = filt.est.extra["gamma"]
    np.testing.assert_allclose(g[1], 0.01 + 1e-4 * 0.0, atol=1.1e-4)   # within a snapshot
    np.testing.assert_allclose(g[[0, 2]], 0.01 + 1e-4 * 29.9)
    assert filt.P[1, gamma.start, 0] == 0.0 and filt.P[0, gamma.start, 0] == 1e-3
    assert (np.diag(filt.P[1, gamma, gamma]) >= np.diag(var_before)).all()
    assert np.allclose(filt.P[1], filt.P[1].T)
    assert mon.calibration_restores.tolist() == [0, 1, 0]
