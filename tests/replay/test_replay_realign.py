"""Re-alignment and failing loudly on the shared real logs.

GIVEN the ArduCopter 3.3 loiter log whose records all stop for 22 s in flight (from
~30.9 s), and the PX4 log without GNSS
WHEN each is replayed with default settings (as `kns replay LOG` does)
THEN the gap is not bridged but re-aligned: one re-alignment, counted, in reset_counter,
the covariance reset to the initial one (the horizontal sigma after it as at the first
alignment, above the one before), the tilt against the autopilot 5 deg rms or less over the whole log, the gap and
the headings' sources in the warnings; an outage 30 s of GNSS after the re-alignment ends
within 2 sigma of the GPS; the PX4 log exits 2 and its summary.json says why.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from drivers.logs import read_log
from kns_service.cli import main
from kns_service.logreplay import (DEFAULT_PROFILE, Outage, ReplayOptions, load_fusion_config,
                                   replay_log)

LOGS = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "logs"
GAP_LOG = LOGS / "arducopter-3.3dev-loiter-rtl-gap.bin"
NO_GNSS = LOGS / "px4-sample-no-gnss.ulg"


@pytest.mark.skipif(not GAP_LOG.exists(), reason="shared logs not present")
def test_gap_in_flight_is_realigned_and_tilt_holds():
    r = replay_log(read_log(GAP_LOG), load_fusion_config(DEFAULT_PROFILE), ReplayOptions())
    s = r.summary
    assert s["fusion_counters"]["realignments"] == 1
    assert s["fusion_counters"]["imu_gap_bridged"] == 0
    (gap,) = s["imu_gaps"]
    assert gap["length_s"] > 20.0 and 30.0 < gap["t_s"] < 32.0
    realign = next(t for t in s["mode_transitions"] if t["to"] == "align" and t["from"] != "align")
    assert "IMU gap" in realign["reason"]
    # counted in reset_counter, the covariance started again
    tr = r.trace
    before = tr.t_s < gap["t_s"]
    after = tr.t_s > gap["t_s"] + gap["length_s"]
    assert tr.reset_counter[after][0] > tr.reset_counter[before][-1]
    sig_h = np.hypot(tr.sigma_ned_m[:, 0], tr.sigma_ned_m[:, 1])
    # the covariance starts again from the initial one: as at the first alignment
    assert sig_h[after][0] == pytest.approx(sig_h[0], rel=0.05)
    assert sig_h[after][0] > 1.5 * sig_h[before][-1]
    assert s["vs_autopilot"]["tilt_all_deg"]["rms"] <= 5.0
    assert s["reached_end"] and not s["failures"]
    assert any("IMU gap" in w for w in s["warnings"])
    assert sum(w.startswith("heading from ") for w in s["warnings"]) == 2


@pytest.mark.skipif(not GAP_LOG.exists(), reason="shared logs not present")
def test_outage_soon_after_a_realignment_is_honest():
    """Re-aligned at 59 s inside an outage (54-84 s), 30 s of GNSS, outage 114-144 s: the
    rotor-drag coefficients, still loosely known, are not re-learnt from the drifting
    velocity (they were: mu_y -> 0.01 1/s, 421 m off with a sigma of 117 m)."""
    opts = ReplayOptions(outages=(Outage(54.0, 30.0), Outage(114.0, 30.0)))
    r = replay_log(read_log(GAP_LOG), load_fusion_config(DEFAULT_PROFILE), opts)
    o = r.outages[1]
    assert o.kns_drift_h_m < 60.0 and o.kns_drift_h_m < 0.1 * o.dr_drift_h_m, o.as_dict()
    assert o.kns_drift_h_m <= 2.0 * o.kns_sigma_h_m, o.as_dict()


@pytest.mark.skipif(not NO_GNSS.exists(), reason="shared logs not present")
def test_no_gnss_exits_2_with_the_reason_in_the_summary(tmp_path, capsys):
    rc = main(["replay", str(NO_GNSS), "--no-plots", "--out", str(tmp_path / "out")])
    assert rc == 2
    assert "no GNSS" in capsys.readouterr().err
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert any("no GNSS" in f for f in s["failures"])


@pytest.mark.skipif(not GAP_LOG.exists(), reason="shared logs not present")
def test_autopilot_position_from_the_ekf_where_pos_is_absent():
    """The 3.3 log has EKF1 but no POS: its PN/PE/PD about an origin fitted to the GPS
    sit on the GPS track within the EKF's own error (metres), through the flight."""
    log = read_log(GAP_LOG)
    pos, g = log.reference["autopilot_position"], log.reference["gps"]
    assert pos.source == "EKF1 PN/PE/PD" and "fitted to GPS" in pos.attrs["origin"]
    lat = np.interp(g.t_s, pos.t_s, pos["lat_rad"])
    lon = np.interp(g.t_s, pos.t_s, pos["lon_rad"])
    d_h = 6378137.0 * np.hypot(lat - g["lat_rad"], (lon - g["lon_rad"]) * np.cos(g["lat_rad"]))
    # (the first seconds, before the EKF fuses GPS, and the gap are metres off)
    assert np.median(d_h) < 1.0 and np.percentile(d_h, 95) < 8.0, (np.median(d_h), d_h.max())
    # and it moves with the vehicle: the track spans what the GPS's does
    span = lambda x: np.ptp(x) * 6378137.0
    assert span(pos["lat_rad"]) == pytest.approx(span(g["lat_rad"]), rel=0.2)


def test_plot_lines_break_at_gaps_and_wraps():
    from kns_service.logreplay import _broken, _limits_of
    t = np.array([0.0, 0.1, 0.2, 5.0, 5.1])
    y = np.array([170.0, 179.0, -179.0, 0.0, 1.0])
    tb, yb = _broken(t, y, max_gap_s=3.0, wrap=180.0)
    # a NaN before -179 (the wrap) and before 5.0 (the gap); nothing else changed
    assert np.isnan(yb).sum() == 2 and np.isnan(tb).sum() == 2
    assert list(yb[np.isfinite(yb)]) == list(y)
    assert np.isnan(yb[2]) and np.isnan(tb[4])
    assert _limits_of(np.array([1.0, np.nan]), np.array([-4.0]), np.zeros(0)) == (-4.0, 1.0)
