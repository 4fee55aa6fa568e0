"""ArduPilot DataFlash logs (the shared real logs): the reader, and the replay beside GPS
and the autopilot's solution, with 30 s GNSS outages in flight.

GIVEN the ArduCopter 3.4.4 log (25 Hz IMU, 5 Hz GPS with GPA accuracies, EKF NKF1) and
the ArduCopter 3.1.3 log (50 Hz IMU, GPS without GPA, DCM attitude only),
WHEN they are read and replayed with the consumer-mems profile,
THEN the records map to samples and references with the log's units and times; KNS runs
to the end, stays within a fraction of a metre of GPS, within about a degree of the
autopilot's roll and pitch; and at the end of every 30 s outage in flight it is several
times closer to GPS than a plain dead reckoning from the same state, the rotor-drag model
(docs/drag.md) holding the velocity that the inertial solution alone loses
(docs/real_logs.md has the figures).
"""
from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest
from pymavlink import DFReader

from drivers.logs import read_log
from drivers.samples import GnssFix, ImuSample
from kns_service.logreplay import Outage, ReplayOptions, load_fusion_config, replay_log

LOGS = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "logs"
LOG_344 = LOGS / "arducopter-3.4.4-log0036.bin"
LOG_313 = LOGS / "arducopter-3.1.3-2014-10-18.bin"
pytestmark = pytest.mark.skipif(not (LOG_344.exists() and LOG_313.exists()),
                                reason="shared DataFlash logs not present")
FAILURE_344_S = 144.0          # log0036 ends in a mechanical failure: tumbling, then a crash
OUTAGES_344 = (30.0, 70.0, 110.0)
OUTAGES_313 = (110.0, 170.0, 230.0, 290.0)


@pytest.fixture(scope="module")
def log344():
    return read_log(LOG_344)


@pytest.fixture(scope="module")
def log313():
    return read_log(LOG_313)


@pytest.fixture(scope="module")
def run344(log344):
    opts = ReplayOptions(outages=tuple(Outage(s, 30.0) for s in OUTAGES_344))
    return replay_log(log344, load_fusion_config("consumer-mems"), opts)


@pytest.fixture(scope="module")
def run313(log313):
    opts = ReplayOptions(outages=tuple(Outage(s, 30.0) for s in OUTAGES_313))
    return replay_log(log313, load_fusion_config("consumer-mems"), opts)


# --- the reader ---------------------------------------------------------------------------
def test_reader_344_samples_and_references(log344):
    assert log344.format == "dataflash" and log344.timeline == "device"
    assert log344.imu_sources() == {"df/IMU:0": 3755, "df/IMU:1": 3755}
    imu = [s for s in log344.samples if s.source == "df/IMU:0"]
    assert imu[0].t_device_s == pytest.approx(224.630352) and imu[0].dt_s is None
    assert 0.039 < imu[1].dt_s < 0.049
    assert imu[0].f_b_mps2[2] == pytest.approx(-9.787, abs=1e-3)       # FRD: z down
    fixes = [s for s in log344.samples if isinstance(s, GnssFix)]
    assert len(fixes) == 753
    f = fixes[0]
    assert math.degrees(f.lat_rad) == pytest.approx(38.8311629, abs=1e-7)
    assert f.h_msl_m == pytest.approx(213.63) and f.h_m == f.h_msl_m     # undulation 0
    assert f.sigma_h_m == pytest.approx(0.49) and f.sigma_vel_mps == pytest.approx(0.16)
    assert f.fix_type == 4 and f.num_sats == 17 and f.valid
    ref = log344.reference
    assert {k: v.source for k, v in ref.items()} == {
        "gps": "df/GPS:0", "autopilot_attitude": "ATT", "autopilot_velocity": "NKF1",
        "autopilot_position": "POS"}
    assert ref["autopilot_attitude"].attrs == {"frame": "imu"}
    assert np.degrees(ref["autopilot_attitude"]["yaw_rad"][0]) == pytest.approx(269.3, abs=0.01)
    assert log344.meta["firmware"].startswith("APM:Copter V3.4.4")
    assert log344.meta["vehicle"] == "multirotor"
    assert log344.counters.total("garbage_bytes") == 0


def test_reader_313_old_formats(log313):
    assert log313.imu_sources() == {"df/IMU:0": 16627, "df/IMU:1": 16627}
    fixes = [s for s in log313.samples if isinstance(s, GnssFix)]
    assert len(fixes) == 1664
    # GPS TimeMS is GPS time of week in this version: the boot time comes from T
    t_imu = [s.t_device_s for s in log313.samples if isinstance(s, ImuSample)]
    assert min(t_imu) <= fixes[0].t_device_s <= max(t_imu)
    assert fixes[0].t_device_s == pytest.approx(313.001)
    # no GPA: no accuracy of the receiver's (HDOP * UERE / sqrt(2) only when asked for)
    assert fixes[0].sigma_h_m is None
    guessed = [s for s in read_log(LOG_313, uere_m=3.0).samples if isinstance(s, GnssFix)]
    assert guessed[0].sigma_h_m == pytest.approx(1.68 * 3.0 / math.sqrt(2.0))
    att = log313.reference["autopilot_attitude"]
    assert att.attrs["frame"] == "vehicle"                   # DCM: AHRS_TRIM applied
    assert att.attrs["trim_rad"][1] == pytest.approx(0.0195255, abs=1e-6)
    assert "autopilot_velocity" not in log313.reference
    assert log313.meta["autopilot_estimator"] == "DCM"


def _record_offsets(path: Path, kind: str, n: int) -> list[int]:
    reader = DFReader.DFReader_binary(str(path))
    out = []
    while len(out) < n:
        before = reader.offset
        m = reader.recv_msg()
        if m is None:
            break
        if m.get_type() == kind:
            out.append(before)
    reader.close()
    return out


def test_reader_counts_corruption_and_keeps_the_records_after_it(tmp_path):
    data = bytearray(LOG_344.read_bytes()[:400_000])
    imu_at = _record_offsets(LOG_344, "IMU", 800)
    nan_at = imu_at[700]
    data[nan_at + 3 + 8:nan_at + 3 + 12] = struct.pack("<f", float("nan"))   # GyrX = NaN
    garbage = b"\x55\xaa" * 50
    for cut in sorted((imu_at[300], imu_at[500]), reverse=True):             # at record starts
        data[cut:cut] = garbage
    data += bytes([0xA3, 0x95]) + data[imu_at[0] + 2:imu_at[0] + 20]         # cut-off tail
    bad = tmp_path / "corrupt.bin"
    bad.write_bytes(bytes(data))
    clean = tmp_path / "clean.bin"
    clean.write_bytes(LOG_344.read_bytes()[:400_000])
    n_clean = read_log(clean).imu_sources()["df/IMU:0"]
    log = read_log(bad)
    assert log.counters.get("df", "garbage_bytes") >= 2 * len(garbage)
    assert log.counters.get("df", "truncated") >= 1
    assert log.counters.get("df/IMU:0", "non_finite") == 1
    assert log.imu_sources()["df/IMU:0"] == n_clean - 1                     # only the NaN lost


# --- the replay -----------------------------------------------------------------------------
def _attitude_deg(run, before_s=np.inf):
    a = run.comparisons["autopilot"]
    m = a["settled"] & (a["t_s"] < before_s)
    return np.degrees(a["d_euler_rad"][m]), np.degrees(a["tilt_rad"][m])


def test_344_with_gnss_tracks_gps_and_the_ekf(run344):
    s = run344.summary
    assert s["reached_end"] and s["imu_source"] == "df/IMU:0"
    assert s["imu_rate_hz"] == pytest.approx(25.0, abs=0.1)
    assert s["mode_transitions"][0]["to"] == "inertial" and s["aligned_at_s"] < 10.0
    assert s["vs_gps"]["epochs_settled"] > 50
    assert s["vs_gps"]["horizontal_m"]["max"] < 2.0          # measured 0.3 m
    assert s["vs_gps"]["down_m"]["max"] < 2.0
    d, tilt = _attitude_deg(run344, FAILURE_344_S)
    rms = np.sqrt(np.mean(d[:, :2] ** 2, axis=0))
    assert (rms < 1.0).all(), rms                             # measured 0.5, 0.6 deg
    assert np.percentile(np.abs(d[:, :2]), 95) < 1.5
    assert tilt.max() < 3.5                                   # measured 2.3 deg
    assert s["vs_autopilot"]["velocity_h_mps"]["rms"] < 0.5   # against NKF1
    assert s["vs_autopilot"]["horizontal_m"]["max"] < 2.0     # against POS


def test_344_outages_kns_beats_dead_reckoning(run344):
    outs = run344.summary["gnss_outages"]
    assert [o["start_s"] for o in outs] == list(OUTAGES_344)
    kns = np.array([o["kns_drift_h_m"] for o in outs])
    dr = np.array([o["dr_drift_h_m"] for o in outs])
    assert all(o["t_eval_s"] > o["start_s"] + 29.0 for o in outs)
    assert (kns < 0.25 * dr).all(), (kns, dr)                 # measured 14/256, 10/182, 6/103
    assert kns.sum() < 0.15 * dr.sum()
    assert (kns < 40.0).all()
    assert all(o["start_error_h_m"] < 1.0 for o in outs)
    s = run344.summary
    assert s["config"]["vehicle"] == "multirotor" and s["config"]["rotor_drag"]
    assert s["fusion_counters"]["drag"] > 300                 # 5 a second while airborne
    lost = [t for t in s["mode_transitions"] if t["from"] == "gnss"]
    assert lost and all(t["reason"].endswith("rotor-drag aided while airborne") for t in lost)


def test_313_with_gnss_tracks_gps_and_the_dcm(run313):
    s = run313.summary
    assert s["reached_end"] and s["imu_rate_hz"] == pytest.approx(50.0, abs=0.1)
    assert s["vs_gps"]["horizontal_m"]["max"] < 2.0          # measured 0.4 m
    d, _ = _attitude_deg(run313)
    rms = np.sqrt(np.mean(d[:, :2] ** 2, axis=0))
    assert (rms < 1.5).all(), rms                             # measured 1.0, 1.3 deg
    assert (np.percentile(np.abs(d[:, :2]), 95, axis=0) < 3.5).all()


def test_313_outages_kns_beats_dead_reckoning(run313):
    outs = run313.summary["gnss_outages"]
    kns = np.array([o["kns_drift_h_m"] for o in outs])
    dr = np.array([o["dr_drift_h_m"] for o in outs])
    assert (kns < 0.7 * dr).all(), (kns, dr)                  # measured 8/84, 14/28, 23/61, 21/78
    assert kns.sum() < 0.45 * dr.sum()
    assert (kns < 60.0).all()


def test_313_outage_without_the_drag_model_drifts_far_more(log313, run313):
    """The same log, the same outage, the vehicle declared not a multirotor: the inertial
    solution alone, with everything the filter learnt, drifts about ten times as far."""
    opts = ReplayOptions(outages=(Outage(110.0, 30.0),), window_s=(0.0, 145.0),
                         vehicle="other")
    plain = replay_log(log313, load_fusion_config("consumer-mems"), opts)
    assert not plain.summary["config"]["rotor_drag"]
    assert plain.fusion_counters["drag"] == 0
    no_drag = plain.summary["gnss_outages"][0]["kns_drift_h_m"]
    with_drag = run313.summary["gnss_outages"][0]["kns_drift_h_m"]
    assert with_drag < 0.3 * no_drag, (with_drag, no_drag)    # measured 7.6 against 82


def test_replay_is_deterministic(log344):
    opts = ReplayOptions(window_s=(0.0, 40.0))
    cfg = load_fusion_config("consumer-mems")
    a, b = replay_log(log344, cfg, opts), replay_log(log344, cfg, opts)
    assert np.array_equal(a.trace.lat_rad, b.trace.lat_rad)
    assert np.array_equal(a.trace.euler_rad, b.trace.euler_rad)
    assert a.trace.t_s[-1] <= 40.0
