"""Time alignment: clock models under a K-times-faster device clock with jittery delays,
clock restarts, TIMESYNC, the reorder window, and the output predictor against the fusion
core's own propagation."""
from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from drivers.samples import GnssFix, ImuSample, TimeSync
from kns_service.config import TimingConfig
from kns_service.timing import ClockModel, SourceTiming, TimeAligner, TimesyncEstimator

K = 20.0            # device clocks 20x faster than the monotonic clock (--speedup 20)
MIN_DELAY_S = 50e-6


def _delays(rng, n, spikes=True):
    """Transport delays (monotonic s): a floor, an exponential part, rare 10 ms spikes."""
    d = MIN_DELAY_S + rng.exponential(300e-6, n)
    if spikes:
        d[rng.random(n) < 0.01] += 0.010
    return d


def test_clock_model_rate_and_offset_under_speedup_and_jitter(rng):
    # GIVEN a device clock t_dev = 1000 + K t_mono and receive delays with spikes
    t_mono = np.arange(0.0, 10.0, 1.0 / (100 * K)) + 500.0       # 100 Hz device samples
    t_dev = 1000.0 + K * (t_mono - 500.0)
    t_rx = t_mono + _delays(rng, t_mono.size)
    m = ClockModel("imu")
    # WHEN it observes them
    for d, r in zip(t_dev, t_rx):
        m.observe(d, r)
    # THEN the rate is 1/K and the mapping sits on the delay floor
    assert m.rate == pytest.approx(1.0 / K, rel=1e-4)
    probe = t_dev[-100:]
    err = np.array([m.to_mono(d) for d in probe]) - (500.0 + (probe - 1000.0) / K)
    assert np.abs(err - MIN_DELAY_S).max() < 2e-4
    assert m.to_device(m.to_mono(1234.5)) == pytest.approx(1234.5, abs=1e-9)
    assert m.restarts == 0


def test_slow_source_fits_its_rate_from_two_samples(rng):
    m = ClockModel("gnss")
    for k in range(5):                                   # 1 Hz device fixes at K=20
        m.observe(300000.0 + k, 10.0 + k / K + MIN_DELAY_S)
    assert m.restarts == 0
    assert m.rate == pytest.approx(1.0 / K, rel=1e-6)


def test_clock_model_restarts_on_jumps_and_keeps_its_rate(rng):
    m = ClockModel("gnss", jump_s=1.0)
    t = 0.0
    for k in range(200):
        t = k * 0.05
        m.observe(604000.0 + k * 0.05 * K, 100.0 + t + 1e-4)
    # GPS week rollover: time of week goes back by 604800 s
    assert m.observe(604000.0 + 200 * 0.05 * K - 604800.0, 100.0 + 10.0 + 1e-4)
    assert m.restarts == 1 and m.rate == pytest.approx(1.0 / K, rel=1e-6)
    assert m.to_mono(604000.0 + 201 * 0.05 * K - 604800.0) == pytest.approx(110.05 + 1e-4, abs=1e-6)
    # a device clock jumping forward by an hour is an arrival "before" it could be: restart
    assert m.observe(604000.0 + 3600.0 * K, 110.1)
    assert m.restarts == 2


def test_a_stale_fix_on_resuming_is_late_not_a_reason_to_restart():
    """GIVEN 5 Hz fixes on a real-time clock, then a 60 s outage; on resuming the receiver
    first sends one stale fix (the epoch after its last one, 60 s late -- ArduPilot SITL's
    passed-through GNSS does), then on-time fixes again. THEN no restart: the stale fix is
    late (above the envelope), the next one on time."""
    m = ClockModel("gnss", jump_s=1.0)
    for k in range(100):
        m.observe(300000.0 + 0.2 * k, 50.0 + 0.2 * k + 1e-3)
    last = 300000.0 + 0.2 * 99
    t_resume = 50.0 + 0.2 * 99 + 60.0
    assert not m.observe(last + 0.2, t_resume)                  # the stale fix
    for k in range(1, 20):                                      # on time again
        assert not m.observe(last + 60.0 + 0.2 * k, t_resume + 0.2 * k + 1e-3)
    assert m.restarts == 0
    assert m.to_mono(last + 62.0) == pytest.approx(50.0 + 0.2 * 99 + 62.0 + 1e-3, abs=1e-3)


def test_timesync_estimator_offset_and_rtt_gate():
    est = TimesyncEstimator(max_rtt_s=0.01)
    ts1 = 50_000_000_000                                  # our request at 50 s
    reply = TimeSync(t_device_s=0.0, t_rx_s=50.002, source="fc/TIMESYNC",
                     tc1_ns=1_234_001_000_000, ts1_ns=ts1)
    t_peer, t_mono = est.reply(reply)
    assert t_mono == pytest.approx(50.001) and t_peer == pytest.approx(1234.001)
    assert est.offset_s == pytest.approx(1234.001 - 50.001) and est.rtt_s == pytest.approx(0.002)
    slow = TimeSync(t_device_s=0.0, t_rx_s=50.5, source="fc/TIMESYNC", tc1_ns=1, ts1_ns=ts1)
    assert est.reply(slow) is None and est.rejected == 1


def _imu(t_dev, t_rx, source="imu/KNS_IMU", dt=0.01):
    return ImuSample(t_device_s=t_dev, t_rx_s=t_rx, source=source, dtheta_b_rad=(0.0, 0.0, 0.0),
                     dv_b_mps=(0.0, 0.0, -9.81 * dt), dt_s=dt)


def _fix(t_dev, t_rx, source="gnss/NAV-PVT"):
    return GnssFix(t_device_s=t_dev, t_rx_s=t_rx, source=source, lat_rad=1.0, lon_rad=0.5,
                   h_m=100.0, fix_type=3, ready=True, t_valid_s=t_dev)


def _aligner(window_s=0.01, **kw):
    cfg = TimingConfig(reorder_window_s=window_s, **kw)
    zero = {"imu": 0.0, "gnss": 0.0, "radar": 0.0, "doppler": 0.0}
    return TimeAligner(cfg, {"imu": SourceTiming("imu", False, zero),
                             "gnss": SourceTiming("gnss", False, dict(zero, gnss=0.05)),
                             "fc": SourceTiming("imu", False, zero)})


def test_other_domains_map_onto_the_primary_timeline(rng):
    # GIVEN an IMU clock (1000 + K t) and a GNSS time of week (302400 + K t), both 20x fast,
    # arriving with jittery delays
    al = _aligner()
    released = []
    n = 100 * 8 * int(K)                                   # 8 s monotonic at 100 Hz device
    t_mono = 20.0 + np.arange(n) / (100 * K)
    d_imu, d_gnss = _delays(rng, n), _delays(rng, n)
    for k in range(n):
        al.add("imu", _imu(1000.0 + k * 0.01, t_mono[k] + d_imu[k]))
        if k % 100 == 0:
            al.add("gnss", _fix(302400.0 + k * 0.01, t_mono[k] + d_gnss[k]))
        released += al.release()
    fixes = [(t, s) for t, s in released if isinstance(s, GnssFix)]
    # THEN a fix lands on the IMU time of the same instant, less its configured latency
    late = fixes[len(fixes) // 2:]
    err = [t - (s.t_device_s - 302400.0 + 1000.0 - 0.05) for t, s in late]
    assert max(abs(e) for e in err) < 0.01                 # 0.5 ms monotonic at K=20
    times = [t for t, _ in released]
    assert all(b >= a for a, b in zip(times, times[1:]))
    assert al.counters["late_dropped"] == 0


def test_reorder_window_sorts_late_arrivals_and_counts_the_too_late():
    al = _aligner(window_s=0.05, late_drop_s=0.2)
    out = []
    for k in range(100):                                   # real time: device = monotonic
        al.add("imu", _imu(10.0 + k * 0.01, 10.0 + k * 0.01 + 1e-4))
        if k == 50:
            # the FC-domain fix of 0.03 s ago (same clock as the IMU) arrives now: in time
            al.add("fc", _fix(10.0 + 0.47, 10.0 + 0.5 + 2e-4, source="fc/GPS_INPUT:0"))
            # and one 0.1 s behind the core: fused at its own time (the INS history has it)
            al.add("fc", _fix(10.0 + 0.36, 10.0 + 0.5 + 3e-4, source="fc/GPS_INPUT:0"))
            # and one far too late: dropped
            al.add("fc", _fix(10.0 + 0.1, 10.0 + 0.5 + 4e-4, source="fc/GPS_INPUT:0"))
        out += al.release()
    imu_times = [t for t, s in out if isinstance(s, ImuSample)]
    assert all(b > a for a, b in zip(imu_times, imu_times[1:]))
    fixes = [(t, k) for k, (t, s) in enumerate(out) if isinstance(s, GnssFix)]
    (t_late, k_late), (t_ok, _) = fixes
    assert t_late == pytest.approx(10.36, abs=1e-9)       # its own time, behind the core ...
    assert out[k_late - 1][0] > t_late                     # ... released after the core passed it
    assert t_ok == pytest.approx(10.47, abs=1e-9)          # in order, at its own time
    assert al.counters["late_fused"] == 1 and al.counters["late_dropped"] == 1
    assert al.predictor.pending == al.pending <= 6


def test_primary_clock_restart_continues_the_timeline():
    al = _aligner(window_s=0.0)
    for k in range(300):
        al.add("imu", _imu(500.0 + k * 0.01, 1.0 + k * 0.01 + 1e-4))
    for k in range(300):                                   # the IMU rebooted: time from 0
        al.add("imu", _imu(k * 0.01, 4.0 + k * 0.01 + 1e-4))
    out = al.release()
    times = [t for t, _ in out]
    assert all(b > a for a, b in zip(times, times[1:]))
    assert al.counters["timeline_restarts"] == 1
    assert times[-1] == pytest.approx(500.0 + 299 * 0.01 + 0.01 + 299 * 0.01, abs=1e-9)


def test_secondary_imu_is_not_fused():
    al = _aligner(window_s=0.0)
    al.add("imu", _imu(1.0, 1.0))
    assert al.add("fc", _imu(1.01, 1.01, source="fc/HIGHRES_IMU:0")) == "imu_secondary"
    assert al.primary_source == "imu/KNS_IMU"
    assert len(al.release()) == 1


@pytest.fixture(scope="module")
def core_in_flight():
    """A FusionCore in GNSS-aided flight, and the IMU samples that follow."""
    from dataclasses import replace
    from kns_service.fusion import FusionConfig, FusionCore
    from sim_link.scenario import load_scenario
    from sim_link.stream import SimulatedFlight
    from sim_link.trajectory import Segment

    scn = load_scenario("paper-gnss")
    segs = (Segment("hold", duration_s=35.0),) + scn.trajectory.segment[:5]
    scn = replace(scn, trajectory=replace(scn.trajectory, segment=segs, duration_s=110.0),
                  timeline=replace(scn.timeline, gnss_on_s=0.0))
    core = FusionCore(FusionConfig())
    later = []
    for t, s in SimulatedFlight(scn, seed=2, rvs=False).samples():
        if t <= 100.0:
            core.push(s, t)
        elif isinstance(s, ImuSample) and len(later) < 30:
            later.append((t, s))
    return core, later


def test_output_predictor_matches_the_core_over_the_window(core_in_flight):
    # GIVEN the core at t and the next 30 IMU samples (0.3 s, a long reorder window)
    core, later = core_in_flight
    al = _aligner()
    for t, s in later:
        al.predictor.add(t, s)
    est = core.filter.est
    bias = tuple(map(float, est.gyro_bias_radps[0])), tuple(map(float, est.accel_bias_mps2[0]))
    # WHEN the predictor carries the core's solution over them
    pred = al.predictor.predict(core.solution(), bias)
    ahead = copy.deepcopy(core)
    for t, s in later:
        ahead.push(s, t)
    ref = ahead.solution()
    # THEN it lands where the core itself gets
    from kns_service.nav import earth
    assert pred.t_s == ref.t_s
    e = earth.position_error_ned_m(pred.lat_rad, pred.lon_rad, pred.h_m, ref.lat_rad, ref.lon_rad,
                                   ref.h_m)
    assert np.linalg.norm(e) < 0.02
    assert np.linalg.norm(np.subtract(pred.v_n_mps, ref.v_n_mps)) < 0.005
    dq = np.abs(np.dot(pred.q_nb, ref.q_nb))
    assert 2 * math.acos(min(1.0, dq)) < 1e-4
    s0 = core.solution()                                   # and it did move the state
    moved = earth.position_error_ned_m(pred.lat_rad, pred.lon_rad, pred.h_m, s0.lat_rad,
                                       s0.lon_rad, s0.h_m)
    assert np.linalg.norm(moved) > 10.0


def test_compiled_predictor_matches_its_equations_in_numpy(core_in_flight):
    """The output predictor's compiled integration against the same equations in plain
    numpy, with the attitude as a DCM (C <- exp(-[zeta x]) C exp([phi x]), scipy's
    rotation-vector exponential) instead of the quaternion kernels."""
    from scipy.spatial.transform import Rotation

    from kns_service.nav import earth
    core, later = core_in_flight
    al = _aligner()
    for t, s in later:
        al.predictor.add(t, s)
    bg, ba = np.array([1e-4, -2e-4, 5e-5]), np.array([0.02, -0.01, 0.03])
    sol = core.solution()
    pred = al.predictor.predict(sol, (tuple(bg), tuple(ba)))
    lat0, lon, h = sol.lat_rad, sol.lon_rad, sol.h_m
    lat, v = lat0, np.array(sol.v_n_mps)
    w, x, y, z = sol.q_nb
    C = Rotation.from_quat([x, y, z, w]).as_matrix()
    r_n, r_e = (float(r) for r in earth.radii_m(lat0))
    g = float(earth.gravity_mps2(lat0, h))
    w_ie = earth.OMEGA_IE_RADPS * np.array([np.cos(lat0), 0.0, -np.sin(lat0)])
    for _, row in al.predictor._pending:
        row = np.array(row)
        dt = row[6]
        dth, dv = row[:3] - bg * dt, row[3:6] - ba * dt
        rn, re = r_n + h, r_e + h
        w_en = np.array([v[1] / re, -v[0] / rn, -v[1] * np.tan(lat0) / re])
        C = Rotation.from_rotvec(-(w_ie + w_en) * dt).as_matrix() @ C @ \
            Rotation.from_rotvec(dth).as_matrix()
        v1 = v + C @ dv - np.cross(2 * w_ie + w_en, v) * dt + np.array([0.0, 0.0, g * dt])
        lat += 0.5 * (v[0] + v1[0]) * dt / rn
        lon += 0.5 * (v[1] + v1[1]) * dt / (re * np.cos(lat0))
        h -= 0.5 * (v[2] + v1[2]) * dt
        v = v1
    assert pred.t_s == later[-1][0]
    e = earth.position_error_ned_m(pred.lat_rad, pred.lon_rad, pred.h_m, lat, lon, h)
    assert np.linalg.norm(e) < 1e-6
    assert np.allclose(pred.v_n_mps, v, rtol=0, atol=1e-9)
    w, x, y, z = pred.q_nb
    assert np.allclose(Rotation.from_quat([x, y, z, w]).as_matrix(), C, rtol=0, atol=1e-13)
    assert np.allclose(pred.omega_b_radps, np.array(al.predictor._pending[-1][1][7:]) - bg,
                       rtol=0, atol=1e-15)


def test_rate_holds_while_the_receiver_falls_behind_for_a_while(rng):
    # GIVEN a receiver that falls 0.2 s behind over 2 s and catches up (a busy event loop),
    # twice, in 20 s of a 20x device clock
    t_mono = 100.0 + np.arange(0.0, 20.0, 1.0 / (100 * K))
    lag = np.zeros_like(t_mono)
    for start in (5.0, 13.0):
        u = t_mono - 100.0 - start
        lag += np.where((u > 0) & (u < 2.0), 0.1 * u, 0.0)
        lag += np.where((u >= 2.0) & (u < 2.2), 0.2 - (u - 2.0), 0.0)
    m = ClockModel("imu")
    for d, r in zip(K * (t_mono - 100.0), t_mono + lag + _delays(rng, t_mono.size, spikes=False)):
        m.observe(d, r)
    # THEN the rate is still the device clock's
    assert m.rate == pytest.approx(1.0 / K, rel=1e-3)


def test_aiding_waits_for_the_next_output_instant_but_not_forever():
    al = _aligner(window_s=0.0, aiding_defer_s=0.02)
    for k in range(10):
        al.add("imu", _imu(10.0 + k * 0.001, 10.0 + k * 0.001))
    al.add("fc", _fix(10.004, 10.0095, source="fc/GPS_INPUT:0"))
    held = al.release(hold_aiding=True)               # no output instant now: the fix waits
    assert [t for t, _ in held] == pytest.approx([10.0, 10.001, 10.002, 10.003, 10.004])
    assert al.pending == 6                             # the fix and the IMU behind it
    out = al.release(hold_aiding=False)                # right after an output: all go
    assert isinstance(out[0][1], GnssFix) and len(out) == 6
    for k in range(10, 40):                            # 30 ms later and still no output:
        al.add("imu", _imu(10.0 + k * 0.001, 10.0 + k * 0.001))
    al.add("fc", _fix(10.012, 10.04, source="fc/GPS_INPUT:0"))
    out = al.release(hold_aiding=True)                 # overdue by > aiding_defer_s: goes
    assert any(isinstance(s, GnssFix) for _, s in out)
    assert al.counters["late_fused"] == 0


def _timesync_reply(t_peer_s, t_request_s, rtt_s=0.002):
    return TimeSync(t_device_s=0.0, t_rx_s=t_request_s + rtt_s, source="fc/TIMESYNC",
                    tc1_ns=round(t_peer_s * 1e9), ts1_ns=round(t_request_s * 1e9))


def test_one_timesync_reply_off_is_no_warning_a_clock_that_keeps_differing_is(caplog):
    # GIVEN the FC's IMU clock (device 1000 s at monotonic 20 s) known from its messages
    al = _aligner(timesync_max_rtt_s=0.01, timesync_tolerance_s=0.02)
    for k in range(300):
        al.add("fc", _imu(1000.0 + k * 0.01, 20.0 + k * 0.01 + 0.001, source="fc/HIGHRES_IMU"))
    with caplog.at_level("INFO", logger="kns_service.timing"):
        # WHEN one reply is 0.25 s off (ArduCopter SITL at its boot), then consistent ones
        al.timesync_reply("fc", _timesync_reply(1003.25, 23.0))
        for k in range(3):
            al.timesync_reply("fc", _timesync_reply(1004.0 + k, 24.0 + k))
        # THEN it is counted and said once at info level, no warning
        assert al.counters["timesync_inconsistent"] == 1 and al.counters["timesync_used"] == 3
        assert [r.levelname for r in caplog.records] == ["INFO"]
        # WHEN the replies keep differing: a warning at the third in a row, once
        for k in range(5):
            al.timesync_reply("fc", _timesync_reply(1007.3 + k, 27.0 + k))
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1 and "3 replies in a row" in warnings[0]
    assert al.counters["timesync_inconsistent"] == 6
