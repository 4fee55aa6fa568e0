"""Spoofing detection bench: each threat of a table flown by a batch of realizations of a
scenario (GNSS kept on, the threat from ``ONSET_S``), the spoofing monitor's detection
time and the maximum error of the filter's output against truth (docs/spoofing.md)."""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .montecarlo import run_montecarlo
from .sensors.spoofer import GnssThreat

ONSET_S = 300.0               # the threat starts here (150 s after GNSS-on in paper-rvs)
AFTER_S = 180.0               # flown this long after the onset


@dataclass(frozen=True)
class ThreatCase:
    """One row of the bench: a threat and the issue's bar for it."""

    label: str
    threat: GnssThreat
    detect_within_s: float | None     # None: refusal from the first epoch is the bar
    max_error_m: float


def threat_cases() -> list[ThreatCase]:
    """The threat table (issue 18's bars)."""
    def drag(rate, az=90.0):
        return GnssThreat(kind="drag_off", start_s=ONSET_S, rate_mps=rate, azimuth_deg=az)
    return [
        ThreatCase("drag-off 0.1 m/s", drag(0.1), 60.0, 15.0),
        ThreatCase("drag-off 0.5 m/s", drag(0.5, 200.0), 20.0, 10.0),
        ThreatCase("drag-off 2 m/s", drag(2.0, 315.0), 5.0, 10.0),
        ThreatCase("drag-off 0.5 m/s up", replace(drag(0.5), vertical=True), 20.0, 10.0),
        ThreatCase("jump 50 m", GnssThreat(kind="jump", start_s=ONSET_S,
                                           offset_ned_m=(30.0, 40.0, 0.0)), None, 10.0),
        ThreatCase("meaconing 2 s", GnssThreat(kind="meaconing", start_s=ONSET_S, delay_s=2.0),
                   10.0, 10.0),
        ThreatCase("time 1 s walk", GnssThreat(kind="time", start_s=ONSET_S, delay_s=1.0,
                                               rate_mps=0.05), 60.0, 15.0),
        ThreatCase("jamming 60 s", GnssThreat(kind="jamming", start_s=ONSET_S, duration_s=60.0),
                   None, 10.0),
    ]


def threat_scenario(scn, threat: GnssThreat):
    """``scn`` with GNSS on to the end (no loss) and the ``threat`` (judged from its onset
    for AFTER_S)."""
    tl = replace(scn.timeline, gnss_lost_s=None, gnss_outage=(), gnss_threat=(threat,))
    return replace(scn, timeline=tl)


def case_row(case: ThreatCase, res) -> dict:
    """Detection and error figures of one threat case from its BatchResult."""
    t = res.t_s
    e_h = np.hypot(res.pos_err_ned_m[..., 0], res.pos_err_ned_m[..., 1])     # (R, B)
    after = (t >= case.threat.start_s) & (t <= case.threat.start_s + AFTER_S)
    before = (t >= case.threat.start_s - 100.0) & (t < case.threat.start_s)
    det = res.spoof_detected_s - case.threat.start_s
    detected = np.isfinite(det) & (det >= 0.0)
    early = np.isfinite(det) & (det < 0.0)
    row = {
        "threat": case.label, "runs": int(e_h.shape[1]),
        "detected": int(detected.sum()), "alarm_before_onset": int(early.sum()),
        "detection_s_median": float(np.median(det[detected])) if detected.any() else None,
        "detection_s_max": float(det[detected].max()) if detected.any() else None,
        "onset_error_s_median": (float(np.median(res.spoof_onset_s[detected]
                                                 - case.threat.start_s))
                                 if detected.any() else None),
        "max_error_h_m": float(np.nanmax(e_h[after])),
        "max_error_h_before_m": float(np.nanmax(e_h[before])),
        "bar_detect_within_s": case.detect_within_s, "bar_max_error_m": case.max_error_m,
    }
    within = (case.detect_within_s is None
              or (detected.all() and row["detection_s_max"] <= case.detect_within_s))
    row["meets_bar"] = bool(within and row["max_error_h_m"] <= case.max_error_m
                            and not early.any())
    return row


def run_threat_bench(scn, fcfg, runs: int, seed: int = 1, workers: int = 2,
                     show_progress: bool = True, cases=None) -> list[dict]:
    """Every threat case on ``runs`` realizations of ``scn``; one row each."""
    rows = []
    for case in cases or threat_cases():
        res, wall = run_montecarlo(threat_scenario(scn, case.threat), fcfg, runs, seed=seed,
                                   workers=workers, show_progress=show_progress)
        row = case_row(case, res)
        row["wall_s"] = round(wall, 1)
        rows.append(row)
    return rows


def rows_markdown(rows: list[dict]) -> str:
    """The bench's table as markdown."""
    def f(x, fmt="{:.1f}"):
        return "-" if x is None else fmt.format(x)
    out = ["| threat | detected | detection s (median / max) | max error after onset, m "
           "| before, m | bar | met |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        bar = (f"detect <= {r['bar_detect_within_s']:g} s, " if r["bar_detect_within_s"]
               else "") + f"<= {r['bar_max_error_m']:g} m"
        out.append(f"| {r['threat']} | {r['detected']}/{r['runs']} | "
                   f"{f(r['detection_s_median'])} / {f(r['detection_s_max'])} | "
                   f"{r['max_error_h_m']:.1f} | {r['max_error_h_before_m']:.1f} | {bar} | "
                   f"{'yes' if r['meets_bar'] else 'NO'} |")
    return "\n".join(out)
