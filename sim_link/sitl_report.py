"""The figures of a SITL flight (:mod:`sim_link.sitl`): errors of EKF3 and of KNS against
SITL's truth, per flight phase, and the table of issue 17.

Every error is horizontal (m) unless named ``vert``; ``vert_bias_m`` is the mean of the
estimate's altitude minus the true one. Phases (monotonic times of ``series.events``):

- ``with_gnss``: airborne at altitude with GNSS, from the box's start to the outage and
  from 30 s after the GNSS is back (its re-acquisition excluded) to the landing;
- ``outage``: the errors at +10/+30/+60 s of the GNSS outage begun at the first corner
  (``at_60s`` just before the GNSS comes back), and the largest;
- ``landed``: the 60 s on the ground, disarmed, with the GNSS off again: the drift is the
  change of the error vector over them (the vehicle does not move).
"""
from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

RECOVERY_S = 30.0


def _arr(rows, cols=None) -> np.ndarray:
    a = np.asarray(rows, dtype=float)
    return a.reshape(-1, cols) if a.size == 0 and cols else a


class Track:
    """A position series (t, north, east, alt) against the truth's frame."""

    def __init__(self, t, n, e, alt) -> None:
        o = np.argsort(t, kind="stable")
        self.t, self.n, self.e, self.alt = (np.asarray(x, float)[o] for x in (t, n, e, alt))

    def at(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return (np.interp(t, self.t, self.n), np.interp(t, self.t, self.e),
                np.interp(t, self.t, self.alt))

    def __len__(self) -> int:
        return len(self.t)


def _ne(lat_e7, lon_e7, lat0, lon0):
    r = 6378137.0
    return (np.radians((np.asarray(lat_e7, float) - lat0) * 1e-7) * r,
            np.radians((np.asarray(lon_e7, float) - lon0) * 1e-7) * r * math.cos(math.radians(lat0 * 1e-7)))


def valid_times(rows) -> tuple[np.ndarray, dict]:
    """Valid times of KNS's GLOBAL_POSITION_INT: its ``time_boot_ms`` is the daemon's
    monotonic clock (mod 2^32 ms), unwrapped next to the arrival; arrival when it is not.
    And how old the stamps are at their arrival at the ground station (median, p95, max).

    The errors are NOT taken at these times but at the arrivals, as the truth's: SITL's
    clock pauses when its process is descheduled (and runs ~2 % slow on a loaded machine),
    which KNS's clock model, made for a flight controller whose clock never stops, takes
    for link delay: its stamps are then up to ~1 s older than the data (see docs)."""
    a = _arr(rows)
    t_rx, tbm = a[:, 0], a[:, 1]
    lag = np.mod(t_rx * 1e3 - tbm, 2.0 ** 32) / 1e3
    ok = (lag >= -0.01) & (lag < 5.0)
    if not ok.any():
        return t_rx, {}
    return (np.where(ok, t_rx - lag, t_rx),
            {"median_s": _r(np.median(lag[ok]), 3), "p95_s": _r(np.percentile(lag[ok], 95), 3),
             "max_s": _r(lag[ok].max(), 3)})


def tracks(series: dict) -> tuple[Track, dict[str, Track], dict]:
    truth = _arr(series["truth"])
    lat0, lon0 = truth[0, 1], truth[0, 2]
    n, e = _ne(truth[:, 1], truth[:, 2], lat0, lon0)
    tr = Track(truth[:, 0], n, e, truth[:, 3])
    out, info = {}, {}
    if series["ekf_gpi"]:
        a = _arr(series["ekf_gpi"])
        n, e = _ne(a[:, 2], a[:, 3], lat0, lon0)
        out["ekf3"] = Track(a[:, 0], n, e, a[:, 4] / 1e3)
    if series["kns_gpi"]:
        a = _arr(series["kns_gpi"])
        _, info["kns_stamp_age"] = valid_times(series["kns_gpi"])
        n, e = _ne(a[:, 2], a[:, 3], lat0, lon0)
        out["kns"] = Track(a[:, 0], n, e, a[:, 4] / 1e3)
    return tr, out, info


def _window(track: Track, truth: Track, spans) -> dict:
    sel = np.zeros(len(track), bool)
    for a, b in spans:
        if a is not None and b is not None:
            sel |= (track.t >= a) & (track.t < b)
    sel &= (track.t >= truth.t[0]) & (track.t <= truth.t[-1])
    if sel.sum() < 5:
        return {"n": int(sel.sum())}
    tn, te, ta = truth.at(track.t[sel])
    dh = np.hypot(track.n[sel] - tn, track.e[sel] - te)
    dv = track.alt[sel] - ta
    return {"n": int(sel.sum()), "horiz_rms_m": _r(np.sqrt(np.mean(dh ** 2))),
            "horiz_max_m": _r(dh.max()), "vert_bias_m": _r(dv.mean()),
            "vert_rms_m": _r(np.sqrt(np.mean(dv ** 2)))}


def _r(x, nd=2):
    return None if x is None or not np.isfinite(x) else round(float(x), nd)


def _err_at(track: Track, truth: Track, t: float) -> dict | None:
    if not len(track) or t < track.t[0] or t > track.t[-1]:
        return None
    # the nearest samples must bracket t closely (no interpolation across a quiet spell)
    i = np.searchsorted(track.t, t)
    gap = track.t[min(i, len(track) - 1)] - track.t[max(i - 1, 0)]
    if gap > 1.0:
        return {"gap_s": _r(gap)}
    en, ee, ea = track.at(t)
    tn, te, ta = truth.at(t)
    return {"horiz_m": _r(math.hypot(en - tn, ee - te)), "north_m": _r(en - tn),
            "east_m": _r(ee - te), "vert_m": _r(ea - ta)}


def _outage(track: Track, truth: Track, t0: float, dur: float) -> dict:
    r = {f"at_{k}s": _err_at(track, truth, t0 + (k if k < dur else dur - 0.05))
         for k in (10, 30, 60) if k <= dur}
    r["at_0s"] = _err_at(track, truth, t0)
    sel = (track.t >= t0) & (track.t <= t0 + dur)
    if sel.any():
        tn, te, _ = truth.at(track.t[sel])
        r["max_m"] = _r(np.hypot(track.n[sel] - tn, track.e[sel] - te).max())
    return r


def _landed(track: Track, truth: Track, t0: float, t1: float) -> dict:
    sel = (track.t >= t0) & (track.t <= t1)
    if sel.sum() < 5:
        return {"n": int(sel.sum())}
    tn, te, ta = truth.at(track.t[sel])
    dn, de, dv = track.n[sel] - tn, track.e[sel] - te, track.alt[sel] - ta
    d = np.hypot(dn - dn[0], de - de[0])
    span = float(track.t[sel][-1] - track.t[sel][0])
    return {"span_s": _r(span, 1), "drift_m": _r(d[-1]), "drift_max_m": _r(d.max()),
            "drift_north_m": _r(dn[-1] - dn[0]), "drift_east_m": _r(de[-1] - de[0]),
            "drift_vert_m": _r(dv[-1] - dv[0]), "error_at_start_m": _r(math.hypot(dn[0], de[0]))}


def log_warnings(log: str) -> list[str]:
    """The WARNING/ERROR/CRITICAL lines of a KNS log (timestamped or plain format)."""
    return [ln for ln in log.splitlines()
            if re.match(r"^(\S+ \S+ )?(WARNING|ERROR|CRITICAL) ", ln)]


def analyse_flight(rec: dict, log: str = "", stats: dict | None = None) -> dict:
    s = rec["series"]
    ev = s["events"]
    plan = rec["plan"]
    res: dict = {"variant": rec["variant"], "error": rec["error"], "wall_s": _r(rec["wall_s"], 0)}
    t_c = ev.get("connected", 0.0)
    res["events_s"] = {k: _r(v - t_c, 1) for k, v in ev.items() if isinstance(v, float)}
    if "left_guided_for" in ev:
        res["left_guided_for"] = ev["left_guided_for"]
    ev = {k: v for k, v in ev.items() if isinstance(v, float)}
    if not s["truth"]:
        res["error"] = res["error"] or "no SIM_STATE recorded"
        return res
    truth, est, info = tracks(s)
    res.update(info)
    res["sitl_clock"] = sitl_clock(s)
    phases = {}
    if plan["outage_s"] > 0:
        spans = [(ev.get("box_start"), ev.get("outage_start")),
                 (ev["outage_end"] + RECOVERY_S if "outage_end" in ev else None, ev.get("land_start"))]
    else:
        spans = [(ev.get("takeoff_done"), ev.get("land_start"))]
    ground = [(ev.get("ekf_ready"), ev.get("armed"))]
    for name, tr in est.items():
        ph = {"with_gnss": _window(tr, truth, spans), "ground_before_arming": _window(tr, truth, ground)}
        if "outage_start" in ev:
            ph["outage"] = _outage(tr, truth, ev["outage_start"], plan["outage_s"])
            if "outage_end" in ev:
                ph["outage"]["after_back_10s"] = _err_at(tr, truth, ev["outage_end"] + 10.0)
        if "landed_outage_start" in ev and "landed_outage_end" in ev:
            ph["landed"] = _landed(tr, truth, ev["landed_outage_start"], ev["landed_outage_end"])
        phases[name] = ph
    res["estimates"] = phases
    modes = [(round(t - t_c, 1), m, a) for t, m, a in s["modes"]]
    res["modes"] = modes
    texts = s["statustext"]
    res["failsafe"] = any("failsafe" in x[3].lower() for x in texts) or "failsafe_mode_change" in ev
    res["box_completed"] = (rec["error"] is None and len(s["corners"]) == plan["legs"])
    res["corners"] = [{"t_s": _r(c[0] - t_c, 1), "corner": c[1], "ekf_at_m": [_r(c[4]), _r(c[5])],
                       "true_at_m": [_r(c[6]), _r(c[7])]} for c in s["corners"]]
    res["statustext"] = _texts(texts, t_c)
    res["ext_nav_accepted"] = any("is using external nav" in x[3] for x in texts)
    res["kns"] = _kns(rec, s, log, stats or {}, ev)
    return res


def sitl_clock(s) -> dict:
    """SITL's clock (SYSTEM_TIME.time_boot_ms) against ours: its rate and how far it fell
    behind (pauses), and the machine's load average during the run."""
    st = _arr(s.get("system_time") or [])
    out: dict = {}
    if len(st) > 10:
        lag = (st[:, 0] - st[0, 0]) - (st[:, 1] - st[0, 1]) / 1e3
        out = {"real_time_factor": _r((st[-1, 1] - st[0, 1]) / 1e3 / (st[-1, 0] - st[0, 0]), 4),
               "fell_behind_s": _r(lag[-1] - lag.min(), 2),
               "largest_step_s": _r(np.max(np.diff(lag)), 2) if len(lag) > 1 else None}
    cpu = _arr(s.get("cpu") or [])
    if len(cpu) and cpu.shape[1] > 2:
        out["load_avg_1min"] = [_r(cpu[:, 2].min()), _r(cpu[:, 2].max())]
    return out


def _texts(texts, t_c) -> list:
    """Each distinct STATUSTEXT once: first time (s), component, severity, text, count."""
    seen: dict = {}
    for t, comp, sev, text in texts:
        key = (comp, text)
        if key in seen:
            seen[key][4] += 1
        else:
            seen[key] = [_r(t - t_c, 1), comp, sev, text, 1]
    return list(seen.values())


def _kns(rec, s, log, stats, ev) -> dict:
    out: dict = {"warnings": log_warnings(log), "daemon_rc": rec.get("daemon_rc")}
    cpu = _arr(s["cpu"])
    a, b = ev.get("armed"), ev.get("land_start") or ev.get("end")
    if len(cpu) >= 2 and a and b:
        sel = (cpu[:, 0] >= a) & (cpu[:, 0] <= b)
        if sel.sum() >= 2:
            c = cpu[sel]
            out["cpu_pct_in_flight"] = _r(100 * (c[-1, 1] - c[0, 1]) / (c[-1, 0] - c[0, 0]), 1)
    if len(cpu) >= 2:
        out["cpu_pct_whole_run"] = _r(100 * (cpu[-1, 1] - cpu[0, 1]) / (cpu[-1, 0] - cpu[0, 0]), 1)
    if stats:
        out["latency_ms"] = stats.get("latency")
        ap = stats.get("autopilot") or {}
        out["streams"] = {k: {"state": v.get("state"), "result": v.get("result"),
                              "measured_hz": _r(v.get("measured_hz"), 1)}
                          for k, v in (ap.get("streams") or {}).items()}
        out["origin"] = ap.get("origin")
        out["autopilot_counters"] = ap.get("counters")
        out["modes"] = stats.get("modes")
        out["codecs"] = stats.get("codecs")
        out["core"] = stats.get("core")
        out["gate"] = stats.get("gate")
    orig = s.get("origin") or []
    if orig and out.get("origin") and out["origin"].get("lat_e7") is not None:
        _, la, lo, al = orig[-1]
        o = out["origin"]
        out["origin_vs_autopilot"] = {"north_m": _r(_ne(o["lat_e7"], o["lon_e7"], la, lo)[0]),
                                      "east_m": _r(_ne(o["lat_e7"], o["lon_e7"], la, lo)[1]),
                                      "alt_m": _r((o["alt_mm_msl"] - al) / 1e3)}
    odo = _arr(s["kns_odom"])
    if len(odo) > 2:
        span = odo[-1, 0] - odo[0, 0]
        out["odometry_hz_at_gcs"] = _r((len(odo) - 1) / span, 1)
        out["odometry_reset_counters"] = sorted({int(x) for x in odo[:, 6]})
        if ev.get("armed"):
            # discontinuities of the solution in flight (the GNSS acquisition comes before)
            fl = odo[odo[:, 0] >= ev["armed"], 6]
            out["odometry_resets_after_arming"] = int(np.count_nonzero(np.diff(fl))) if len(fl) > 1 else 0
        out["odometry_quality_min"] = int(odo[:, 5].min())
    return out


def table(flights: dict[str, dict]) -> dict:
    """The issue's table: EKF3 alone / EKF3 on KNS / KNS own / GPS_INPUT."""
    rows = {}

    def row(f, est):
        if f is None or est not in f.get("estimates", {}):
            return None
        ph = f["estimates"][est]
        wg = ph.get("with_gnss", {})
        o = ph.get("outage", {})
        ld = ph.get("landed", {})
        g = (lambda k: (o.get(k) or {}).get("horiz_m"))
        return {"with_gnss_horiz_rms_m": wg.get("horiz_rms_m"),
                "with_gnss_vert_bias_m": wg.get("vert_bias_m"),
                "outage_10_30_60s_m": [g("at_10s"), g("at_30s"), g("at_60s")],
                "landed_drift_60s_m": ld.get("drift_m"),
                "failsafe": f.get("failsafe"), "box_completed": f.get("box_completed"),
                "error": f.get("error")}

    fa, fo, fg = flights.get("ekf3-alone"), flights.get("odometry"), flights.get("gps_input")
    rows["EKF3 alone"] = row(fa, "ekf3")
    rows["EKF3 on KNS's ODOMETRY"] = row(fo, "ekf3")
    rows["KNS's own (EKF3 on its ODOMETRY)"] = row(fo, "kns")
    rows["KNS's own (beside EKF3 alone)"] = row(fa, "kns")
    rows["EKF3 on KNS's GPS_INPUT"] = row(fg, "ekf3")
    rows["KNS's own (GPS_INPUT, own UBX receiver)"] = row(fg, "kns")
    return {k: v for k, v in rows.items() if v is not None}


def analyse_dir(out: Path) -> dict:
    """result.json of every flight under ``out`` (``out/<variant>/series.json``)."""
    out = Path(out)
    flights = {}
    for p in sorted(out.glob("*/series.json")):
        rec = json.loads(p.read_text())
        d = p.parent
        log = (d / "kns.log").read_text(errors="replace") if (d / "kns.log").exists() else ""
        try:
            stats = json.loads((d / "kns-stats.json").read_text())
        except (OSError, ValueError):
            stats = {}
        f = analyse_flight(rec, log, stats)
        (d / "result.json").write_text(json.dumps(f, indent=1))
        flights[rec["variant"]] = f
    res = {"table": table(flights), "flights": flights}
    (out / "result.json").write_text(json.dumps(res, indent=1))
    return res
