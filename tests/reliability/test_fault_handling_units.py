"""The pieces the fault matrix relies on, one by one (fast): the MAVLink codec's duplicate
and late-frame handling with pymavlink's encoder, the stuck-value detector, the fusion
core bridging an IMU gap and lost IMU samples, the calibration round trip through a
filter, the calibration file's atomic write, and the fault plan's validation."""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.codecs.mavlink import MavlinkCodec
from drivers.samples import DopplerVelocity, GnssFix, ImuSample, RadarAltitude
from drivers.validation import StuckDetector
from kns_service.calibration_store import write_atomic
from kns_service.configschema import ConfigError
from kns_service.fusion import FusionConfig, FusionCore
from kns_service.nav import calibration
from sim_link.faults import SUPPRESSED, SampleFaults, fault_plan


def _frames(n: int, t0_us: int = 1_000_000):
    m = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    out = []
    for k in range(n):
        out.append(m.highres_imu_encode(t0_us + 10_000 * k, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 20,
                                        0x3F).pack(m))
        m.seq = (m.seq + 1) % 256
    return out


def test_duplicate_frames_are_dropped_and_late_imu_frames_do_not_move_the_clock_back():
    f = _frames(6)
    codec = MavlinkCodec("fc")
    got = []
    for data in (f[0], f[1], f[1], f[3], f[2], f[4], f[5]):          # a duplicate; 2 arrives late
        got += codec.feed(data, 0.0)
    c = codec.counters.as_dict()["fc"]
    assert c["duplicate"] == 1 and c["reordered"] == 1 and c["lost_frames"] == 1
    dts = [round(s.dt_s, 4) if s.dt_s else None for s in got]
    assert dts == [None, 0.01, 0.02, 0.01, 0.01]                   # never a doubled interval


def test_a_sender_repeating_its_sequence_number_is_not_a_duplicate():
    m = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)            # pack() never counts
    codec = MavlinkCodec("fc")
    n = sum(len(codec.feed(m.highres_imu_encode(1_000_000 + 10_000 * k, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0,
                                                   0, 0, 20, 0x3F).pack(m), 0.0)) for k in range(5))
    assert n == 5 and codec.counters.get("fc", "duplicate") == 0


def test_stuck_detector():
    det = StuckDetector(max_repeats=3)
    fix = GnssFix(t_device_s=0, t_rx_s=0, source="g", lat_rad=1, lon_rad=1, h_m=1, v_ned_mps=(10.0, 1.0, 0.1))
    assert [det.stuck(fix) for _ in range(6)] == [False] * 4 + [True] * 2
    still = GnssFix(t_device_s=0, t_rx_s=0, source="g", lat_rad=1, lon_rad=1, h_m=1, v_ned_mps=(0.0, 0.0, 0.0))
    assert not any(det.stuck(still) for _ in range(10))             # a receiver's static hold
    # a velocity repeated while the position advances by just that velocity is steady
    # motion (a noiseless simulator's GNSS: ArduCopter SITL at 8 m/s north, issue 17) ...
    r = 6378137.0
    cruise = [GnssFix(t_device_s=0.2 * k, t_rx_s=0, source="r", lat_rad=1 + 1.6 * k / r, lon_rad=1,
                      h_m=0.0, v_ned_mps=(8.0, 0.0, d), t_valid_s=0.2 * k)
              for k in range(10) for d in [None]]
    assert not any(det.stuck(f) for f in cruise)
    descent = [GnssFix(t_device_s=0.2 * k, t_rx_s=0, source="d", lat_rad=1, lon_rad=1,
                       h_m=30.0 - 0.1 * k, v_ned_mps=(0.0, 0.0, 0.5), t_valid_s=0.2 * k)
               for k in range(10)]
    assert not any(det.stuck(f) for f in descent)
    # ... the whole fix repeated is not, nor a velocity held while the position moves otherwise
    frozen = [dataclasses.replace(cruise[-1], t_device_s=2.0 + 0.2 * k, t_valid_s=2.0 + 0.2 * k)
              for k in range(5)]
    assert [det.stuck(f) for f in frozen] == [False] * 3 + [True] * 2
    turning = [GnssFix(t_device_s=0.2 * k, t_rx_s=0, source="t", lat_rad=1, lon_rad=1 + 1.6 * k / r,
                       h_m=0.0, v_ned_mps=(8.0, 0.0, 0.0), t_valid_s=0.2 * k) for k in range(8)]
    assert [det.stuck(f) for f in turning] == [False] * 4 + [True] * 4
    # one message giving two kinds (OPTICAL_FLOW: velocity and height) is tracked per kind
    vel = DopplerVelocity(t_device_s=0, t_rx_s=0, source="o", vx_a_mps=45.0, vz_a_mps=0.2)
    alt = RadarAltitude(t_device_s=0, t_rx_s=0, source="o", height_m=500.0)
    out = []
    for _ in range(6):
        out += [det.stuck(vel), det.stuck(alt)]
    assert out[::2] == [False] * 4 + [True] * 2 and not any(out[1::2])


def _aligned_core(rate_hz=100.0):
    cfg = FusionConfig(imu_rate_hz=rate_hz)
    core = FusionCore(cfg)
    dt = 1.0 / rate_hz
    fix = GnssFix(t_device_s=0, t_rx_s=0, source="g", lat_rad=0.98, lon_rad=0.77, h_m=150.0,
                  v_ned_mps=(0.0, 0.0, 0.0), sigma_h_m=1.0, sigma_v_m=2.0, sigma_vel_mps=0.1, t_valid_s=0.0)
    core.push(fix, 0.0)
    t = 0.0
    while core.filter is None:
        t += dt
        core.push(ImuSample(t_device_s=t, t_rx_s=t, source="i", omega_b_radps=(0.0, 0.0, 0.0),
                            f_b_mps2=(0.0, 0.0, -9.80665), dt_s=dt), t)
    return core, t


def test_imu_gap_is_bridged_with_the_covariance_inflated():
    core, t = _aligned_core()
    p0 = np.diag(core.filter.P[0]).copy()
    t_gap = t + 0.5                                               # 0.5 s without IMU samples
    core.push(ImuSample(t_device_s=t_gap, t_rx_s=t_gap, source="i", omega_b_radps=(0.0, 0.0, 0.0),
                        f_b_mps2=(0.0, 0.0, -9.80665), dt_s=0.5), t_gap)
    assert core.counters["imu_gap"] == 1 and core.counters["imu_gap_bridged"] == 1
    assert core.filter.t_s == pytest.approx(t_gap)
    L = core.filter.layout
    assert np.all(np.diag(core.filter.P[0])[L["psi"]] > p0[L["psi"]] + (0.1 * 0.5) ** 2 * 0.9)
    assert np.isfinite(core.filter.ins.state.lat_rad).all()


def test_lost_imu_sample_interval_is_integrated():
    core, t = _aligned_core()
    n = core.counters["imu_interval_fixed"]
    t2 = t + 0.02                                                  # one sample missing
    core.push(ImuSample(t_device_s=t2, t_rx_s=t2, source="i", omega_b_radps=(0.0, 0.0, 0.0),
                        f_b_mps2=(0.0, 0.0, -9.80665), dt_s=0.01), t2)
    assert core.counters["imu_interval_fixed"] == n + 1 and core.filter.t_s == pytest.approx(t2)


def test_calibration_round_trip_sets_values_and_sigmas():
    core, _ = _aligned_core()
    f = core.filter
    f.est.gyro_bias_radps[:] = [1e-5, -2e-5, 3e-5]
    f.est.tau_gnss_s[:] = 1.1
    cal = calibration.extract(f)
    assert cal["tau_gnss"]["value"] == [1.1] and len(cal["bg"]["sigma"]) == 3
    cal["tau_gnss"]["sigma"] = [0.004]
    fresh, _ = _aligned_core()
    done = calibration.apply(fresh.filter, json.loads(json.dumps(cal)))
    assert "bg" in done and "tau_gnss" in done
    L = fresh.filter.layout
    assert fresh.filter.est.gyro_bias_radps[0] == pytest.approx([1e-5, -2e-5, 3e-5])
    assert math.sqrt(fresh.filter.P[0][L["tau_gnss"], L["tau_gnss"]][0, 0]) == pytest.approx(0.004)
    assert fresh.filter.tau_gnss_prior == (1.1, 0.004)
    # malformed entries are skipped, not applied
    assert calibration.apply(fresh.filter, {"bg": {"value": [1.0], "sigma": [1.0]},
                                            "tau_gnss": {"value": [math.nan], "sigma": [1.0]}}) == []


def test_atomic_write_replaces_whole_files_only(tmp_path):
    p = tmp_path / "cal.json"
    write_atomic(p, b"old")
    write_atomic(p, b"new")
    assert p.read_bytes() == b"new" and oct(p.stat().st_mode & 0o777) == "0o600"
    assert [x.name for x in tmp_path.iterdir()] == ["cal.json"]


def test_fault_plan_is_validated_and_applied():
    with pytest.raises(ConfigError, match="fault\\[0\\].kind"):
        fault_plan([{"kind": "meteor", "start_s": 1.0, "duration_s": 1.0}])
    plan = fault_plan([{"kind": "imu_gap", "start_s": 1.0, "duration_s": 0.5},
                       {"kind": "gnss_step", "start_s": 0.0, "duration_s": 10.0, "value": 100.0}])
    sf = SampleFaults(plan.fault)
    imu = ImuSample(t_device_s=0, t_rx_s=0, source="i", dtheta_b_rad=(0, 0, 0), dv_b_mps=(0, 0, 0), dt_s=0.01)
    assert sf.apply(1.2, "imu", imu)[0] is SUPPRESSED and sf.apply(1.6, "imu", imu)[0] is imu
    fix = GnssFix(t_device_s=0, t_rx_s=0, source="g", lat_rad=1.0, lon_rad=1.0, h_m=1.0, v_ned_mps=(0, 0, 0))
    stepped, _ = sf.apply(2.0, "gnss", fix)
    assert (stepped.lat_rad - 1.0) * 6_371_000.0 == pytest.approx(100.0)
    assert sf.applied == {"imu_gap": 1, "gnss_step": 1}
