"""The table of docs/real_logs.md ("Every log with default settings"): every log in a
folder replayed as ``kns replay LOG`` replays it (the ``consumer-mems`` profile, no
per-log option), then again with 30 s GNSS outages every 60 s through the flight.

Per log:
- the exit ``kns replay`` gives (0, or 2 with the reason: no IMU, no GNSS, never aligned,
  ended unaligned), the IMU rate, alignments and re-alignments, the headings' sources;
- without outages: KNS minus GPS horizontal (settled, rms) and the tilt against the
  autopilot's attitude over every epoch KNS has a solution (rms);
- with outages: two runs of non-overlapping 30 s outages 60 s apart, the first starting
  20 s after the first GNSS fusion and the second 30 s later, so the windows tile the
  flight every 30 s. Per window the horizontal distance to the log's GPS at the last GPS
  epoch inside it, of KNS and of the dead-reckoning baseline (docs/real_logs.md); KNS wins
  a window when its distance is the smaller; error/sigma is that distance over KNS's own
  horizontal sigma sqrt(sN^2 + sE^2) there; its rms over the windows.

    .venv/bin/python benchmarks/real_logs_table.py [LOG_DIR] [--json OUT.json]

prints the markdown table (and each window's figures with ``--windows``). A log with
no usable solution is a row saying why; it is not skipped.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from drivers.logs import read_log  # noqa: E402
from kns_service.logreplay import (DEFAULT_PROFILE, Outage, ReplayOptions,  # noqa: E402
                                   load_fusion_config, replay_log)

LOG_DIR = ROOT.parent / "shared" / "data" / "logs"
OUTAGE_S = 30.0
PERIOD_S = 60.0
FIRST_AFTER_GNSS_S = 20.0       # the first outage this long after the first GNSS fusion


def _first_gnss_s(summary: dict) -> float | None:
    return next((t["t_s"] for t in summary["mode_transitions"] if t["to"] == "gnss"), None)


def _outages(start_s: float, end_s: float) -> tuple[Outage, ...]:
    """Outages of OUTAGE_S every PERIOD_S from ``start_s``, each ending before ``end_s``."""
    starts = np.arange(start_s, end_s - OUTAGE_S, PERIOD_S)
    return tuple(Outage(float(s), OUTAGE_S) for s in starts)


def replay(log, outages=()) -> dict:
    """The summary of ``kns replay`` with default settings (``failures`` filled on the
    errors ``kns replay`` exits 2 with)."""
    cfg = load_fusion_config(DEFAULT_PROFILE)
    try:
        return replay_log(log, cfg, ReplayOptions(outages=tuple(outages))).summary
    except ValueError as exc:
        return {"failures": [str(exc).split(": ", 1)[-1]]}


def evaluate(path: Path) -> dict:
    """One row: the plain replay and the two outage runs."""
    t_wall = time.perf_counter()
    log = read_log(path)
    base = replay(log)
    row = {"log": path.name, "failures": base["failures"]}
    if "imu_rate_hz" in base:
        row.update(imu_rate_hz=base["imu_rate_hz"], vehicle=base["config"].get("vehicle"),
                   aligned_at_s=base["aligned_at_s"],
                   realignments=base["fusion_counters"].get("realignments", 0),
                   headings=[f"{h['source']} at {h['t_s']:.0f} s" for h in base["headings"]],
                   gps_h_rms_m=(base.get("vs_gps") or {}).get("horizontal_m", {}).get("rms"),
                   tilt_rms_deg=(base.get("vs_autopilot") or {}).get("tilt_all_deg", {}).get("rms"),
                   warnings=base["warnings"])
    first = _first_gnss_s(base) if "mode_transitions" in base else None
    windows = []
    if first is not None and not base["failures"]:
        end_s = base["duration_s"]
        for phase in (0.0, OUTAGE_S):
            s = replay(log, _outages(first + FIRST_AFTER_GNSS_S + phase, end_s))
            for o in s.get("gnss_outages", []):
                if o["kns_drift_h_m"] is None or not math.isfinite(o["kns_drift_h_m"] or math.nan):
                    continue
                windows.append({"start_s": o["start_s"], "kns_m": o["kns_drift_h_m"],
                                "dr_m": o["dr_drift_h_m"], "sigma_m": o["kns_sigma_h_m"],
                                "error_over_sigma": o["kns_error_over_sigma"]})
    windows.sort(key=lambda w: w["start_s"])
    row["windows"] = windows
    if windows:
        kns = np.array([w["kns_m"] for w in windows])
        dr = np.array([w["dr_m"] for w in windows])
        ratio = np.array([w["error_over_sigma"] for w in windows], float)
        row.update(won=int(np.sum(kns < dr)), n=len(windows),
                   kns_median_m=float(np.median(kns)), dr_median_m=float(np.median(dr)),
                   error_over_sigma_rms=float(np.sqrt(np.nanmean(ratio ** 2))))
    row["wall_s"] = time.perf_counter() - t_wall
    return row


def _f(x, fmt="{:.1f}"):
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt.format(x)


def markdown(rows: list[dict]) -> str:
    out = ["| log | IMU Hz | exit | aligned at, s | re-alignments | heading from | "
           "KNS − GPS horiz. rms, m | tilt vs autopilot rms, deg | 30 s windows KNS < DR | "
           "median drift KNS / DR, m | error/σ rms at outage ends |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "imu_rate_hz" not in r:
            out.append(f"| `{r['log']}` | — | 2: {'; '.join(r['failures'])} | — | — | — | "
                       "— | — | — | — | — |")
            continue
        exit_ = "0" if not r["failures"] else "2: " + "; ".join(r["failures"])
        won = f"{r['won']} / {r['n']} ({100 * r['won'] / r['n']:.0f} %)" if r.get("n") else "—"
        med = (f"{r['kns_median_m']:.0f} / {r['dr_median_m']:.0f}" if r.get("n") else "—")
        out.append(f"| `{r['log']}` | {r['imu_rate_hz']:.0f} | {exit_} | "
                   f"{_f(r['aligned_at_s'])} | {r['realignments']} | "
                   f"{', '.join(r['headings']) or '—'} | {_f(r['gps_h_rms_m'], '{:.2f}')} | "
                   f"{_f(r['tilt_rms_deg'])} | {won} | {med} | "
                   f"{_f(r.get('error_over_sigma_rms'), '{:.2f}')} |")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("log_dir", nargs="?", type=Path, default=LOG_DIR)
    ap.add_argument("--json", type=Path, help="write every row (and window) here")
    ap.add_argument("--windows", action="store_true", help="print each window too")
    args = ap.parse_args(argv)
    paths = sorted(p for p in args.log_dir.iterdir() if p.suffix in (".bin", ".tlog", ".ulg"))
    rows = []
    for p in paths:
        rows.append(evaluate(p))
        print(f"{p.name}: {rows[-1]['wall_s']:.0f} s", file=sys.stderr)
    print(markdown(rows))
    if args.windows:
        for r in rows:
            for w in r["windows"]:
                print(f"{r['log']} {w['start_s']:.0f} s: KNS {w['kns_m']:.1f} m, DR "
                      f"{w['dr_m']:.1f} m, sigma {w['sigma_m']:.1f} m, "
                      f"error/sigma {w['error_over_sigma']:.2f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
