"""``kns replay``: offline replay of a flight log or a KNS recording.

- Flight logs (``.bin`` ArduPilot DataFlash, ``.tlog`` MAVLink telemetry, ``.ulg`` PX4
  ULog) go through :mod:`kns_service.logreplay`: the KNS solution, comparisons with the
  log's GPS and the autopilot's own solution, GNSS outages beside a dead-reckoning
  baseline, plots and ``summary.json`` (docs/real_logs.md).
- KNS recordings (``.knsrec`` parts, or a directory of them: docs/recorder.md) go through
  :func:`kns_service.replay.replay_session`, the daemon's own pipeline; written are the
  replayed solutions and whether they equal the recorded ones.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from ..configschema import shipped_or_path

LOG_SUFFIXES = (".bin", ".tlog", ".ulg")
RECORDING_SUFFIX = ".knsrec"


def _outage(text: str):
    import argparse

    from ..logreplay import Outage
    try:
        return Outage.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _window(text: str) -> tuple[float, float]:
    import argparse
    try:
        lo, hi = (float(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"window {text!r}: expected START:END in seconds") from None
    if not 0.0 <= lo < hi:
        raise argparse.ArgumentTypeError(f"window {text!r}: need 0 <= START < END")
    return lo, hi


def kind_of(path: Path) -> str:
    """``"log"`` for a flight log, ``"recording"`` for a KNS recording (file or directory)."""
    if path.is_dir() or path.suffix.lower() == RECORDING_SUFFIX:
        return "recording"
    if path.suffix.lower() in LOG_SUFFIXES:
        return "log"
    raise ValueError(f"{path}: not a flight log ({', '.join(LOG_SUFFIXES)}) or a KNS "
                     f"recording ({RECORDING_SUFFIX} or a directory of them)")


def replay_flight_log(args) -> dict:
    """Replay a flight log (see :mod:`kns_service.logreplay`); returns the summary."""
    import logging

    from drivers.logs import read_log

    from ..logreplay import (DEFAULT_PROFILE, ReplayOptions, load_fusion_config, replay_log,
                             write_outputs)
    # --config: a FusionConfig file or a daemon configuration (name or file); else a profile
    config_file = (shipped_or_path(args.config, "", "daemon configuration") if args.config
                   else args.profile or DEFAULT_PROFILE)
    cfg = load_fusion_config(config_file)
    # the records the reader skips are counted and summed up after the replay, not logged
    # one warning each (a foreign or cut-off file then fails in one line)
    counters_log = logging.getLogger("drivers.counters")
    level = counters_log.level
    counters_log.setLevel(logging.ERROR)
    try:
        log = read_log(args.log, geoid_undulation_m=args.geoid_undulation)
    finally:
        counters_log.setLevel(level)
    options = ReplayOptions(imu_source=args.imu, gnss_source=args.gnss,
                            outages=tuple(args.gnss_outage or ()), heading=args.heading,
                            gnss_delay_s=args.gnss_delay, window_s=args.window,
                            vehicle=args.vehicle)
    try:
        result = replay_log(log, cfg, options)
    except ValueError as exc:                # no IMU, no GNSS, never aligned: said in the
        args.out.mkdir(parents=True, exist_ok=True)          # summary too, then exit 2
        failed = {"log": Path(args.log).name, "format": log.format, "failures": [str(exc)],
                  "log_counters": log.counters.as_dict(), "files": ["summary.json"]}
        (args.out / "summary.json").write_text(json.dumps(failed, indent=2, default=str) + "\n")
        raise
    result.summary["config"]["file"] = str(config_file)
    paths = write_outputs(result, args.out, plots=not args.no_plots)
    print(format_summary(result.summary))
    print("written: " + ", ".join(str(p) for p in paths))
    if result.summary["failures"]:           # outputs written, but no usable solution
        raise ValueError(f"{args.log}: " + "; ".join(result.summary["failures"]))
    return result.summary


def _fmt(stats: dict | None, unit: str) -> str:
    if not stats or stats.get("rms") is None:
        return "n/a"
    return f"rms {stats['rms']:.2f} / p95 {stats['p95']:.2f} / max {stats['max']:.2f} {unit}"


def format_summary(s: dict) -> str:
    """A few human-readable lines of a log replay summary."""
    lines = [f"{s['log']}: {s['format']}, {s['duration_s']:.0f} s, IMU {s['imu_source']} "
             f"{s['imu_rate_hz']:.0f} Hz, GNSS {s['gnss_source']} {s['gnss_rate_hz']:.1f} Hz, "
             f"reached end: {s['reached_end']}"]
    rejected = [f"{source} {reason} {n}" for source, counts in s.get("log_counters", {}).items()
                for reason, n in counts.items() if reason != "accepted"]
    if rejected:
        lines.append(f"  skipped while reading: {', '.join(rejected)}")
    for w in s.get("warnings", []):
        lines.append(f"  warning: {w}")
    if "vs_gps" in s:
        g = s["vs_gps"]
        lines.append(f"  KNS - GPS horizontal: {_fmt(g['horizontal_m'], 'm')}; "
                     f"down: {_fmt(g['down_m'], 'm')}")
    if "vs_autopilot" in s:
        a = s["vs_autopilot"]
        lines.append(f"  KNS - autopilot roll: {_fmt(a['roll_deg'], 'deg')}; "
                     f"pitch: {_fmt(a['pitch_deg'], 'deg')}; yaw: {_fmt(a['yaw_deg'], 'deg')}")
        if a.get("tilt_all_deg"):
            lines.append(f"  KNS - autopilot tilt, whole log: {_fmt(a['tilt_all_deg'], 'deg')}")
    for o in s.get("gnss_outages", []):
        kns, dr = o["kns_drift_h_m"], o["dr_drift_h_m"]
        if kns is None or (isinstance(kns, float) and math.isnan(kns)):
            lines.append(f"  outage {o['start_s']:g}+{o['duration_s']:g} s: not evaluated "
                         "(outside the aligned part of the log)")
            continue
        lines.append(f"  outage {o['start_s']:g}+{o['duration_s']:g} s: horizontal drift "
                     f"KNS {kns:.1f} m, dead reckoning {dr:.1f} m")
    return "\n".join(lines)


def replay_kns_recording(args) -> dict:
    """Replay a KNS recording through the daemon's pipeline; writes ``solutions.csv`` and
    ``summary.json``; returns the summary."""
    from ..config import load_config
    from ..replay import replay_session

    config = load_config(args.config) if args.config else None
    res = replay_session(args.log, config)
    if not res.chunks:
        raise ValueError(f"{args.log}: no INPUT records after the session header; nothing to replay")
    args.out.mkdir(parents=True, exist_ok=True)
    lines = ["t_s,mode,valid,lat_deg,lon_deg,h_m,v_n_mps,v_e_mps,v_d_mps,roll_deg,"
             "pitch_deg,yaw_deg,quality,reset_counter"]
    for sol in res.solutions:
        e = [math.degrees(x) for x in sol.euler_rad]
        lines.append(f"{sol.t_s:.6f},{sol.mode},{int(sol.valid)},{math.degrees(sol.lat_rad):.8f},"
                     f"{math.degrees(sol.lon_rad):.8f},{sol.h_m:.3f},"
                     + ",".join(f"{v:.3f}" for v in sol.v_n_mps) + ","
                     + ",".join(f"{v:.3f}" for v in e) + f",{sol.quality},{sol.reset_counter}")
    (args.out / "solutions.csv").write_text("\n".join(lines) + "\n")
    summary = {"recording": str(args.log), "solutions": len(res.solutions),
               "recorded_solutions": len(res.recorded), "identical": res.identical,
               "chunks": res.chunks, "corrupt_records": res.corrupt_records,
               "skipped_bytes": res.skipped_bytes, "truncated": res.truncated,
               "files": ["solutions.csv", "summary.json"]}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    print(f"{args.log}: {len(res.solutions)} solutions replayed, "
          f"identical to the recording: {res.identical}"
          + (" (cut off: replayed up to its last whole record)" if res.truncated else ""))
    return summary


def run_replay(args) -> int:
    try:
        kind = kind_of(args.log)
        if not args.log.exists():
            raise ValueError(f"{args.log}: no such file or directory")
        if kind == "recording":
            if args.gnss_outage or args.profile:
                raise ValueError("--gnss-outage and --profile apply to flight logs only")
            replay_kns_recording(args)
        else:
            replay_flight_log(args)
    except (ValueError, OSError) as exc:     # not a log, an unreadable one, a source it lacks
        print(f"kns replay: {exc}", file=sys.stderr)
        return 2
    return 0


def register(sub) -> None:
    from . import argtypes
    from ..logreplay import HEADING_CHOICES, VEHICLE_CHOICES, profile_names

    p = sub.add_parser(
        "replay", help="replay a flight log (.bin, .tlog, .ulg) or a KNS recording",
        description="Replay a flight log through the fusion core and compare it with the "
                    "log's GPS and the autopilot's solution, or replay a KNS recording "
                    "through the daemon's pipeline.")
    p.add_argument("log", type=Path, help="LOG: .bin, .tlog, .ulg, .knsrec or a directory")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--config", type=argtypes.daemon_config,
                       help="FusionConfig TOML (or a daemon config, shipped name or file: its "
                            "[fusion] table); for a recording, the daemon config to replay with")
    which.add_argument("--profile", type=argtypes.imu_profile,
                       help="IMU profile, a name (" + ", ".join(profile_names())
                            + "; default consumer-mems) or a TOML file")
    p.add_argument("--gnss-outage", action="append", type=_outage, metavar="START:DURATION",
                   help="withhold GNSS from KNS from START for DURATION s (from the log "
                        "start); repeatable")
    p.add_argument("--imu", help="IMU source to fuse (default: the one with most samples)")
    p.add_argument("--gnss", help="GNSS source to fuse (default: the one with most samples)")
    p.add_argument("--heading", choices=HEADING_CHOICES, default="autopilot",
                   help="initial heading: the autopilot's yaw at the start (default; KNS "
                        "reads no magnetometer), the configured one, from GNSS velocity "
                        "in motion, or gyrocompassing")
    p.add_argument("--vehicle", choices=VEHICLE_CHOICES, default="auto",
                   help="multirotor: fuse the rotor-drag model (the accelerometer as an "
                        "air-velocity sensor); other: do not; auto (default): as the log's "
                        "firmware or MAV_TYPE says")
    p.add_argument("--gnss-delay", type=argtypes.number(0.0, 5.0, unit="s"), default=0.0,
                   metavar="S", help="GNSS fixes are valid S seconds before their log time "
                                     "(default 0)")
    p.add_argument("--geoid-undulation", type=argtypes.number(-150.0, 150.0, unit="m"),
                   default=0.0, metavar="M",
                   help="added to the log's MSL heights (default 0: relative comparison)")
    p.add_argument("--window", type=_window, metavar="START:END",
                   help="replay only START..END s from the log start")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--out", type=argtypes.out_dir, required=True, help="output directory")
    p.set_defaults(func=run_replay)
