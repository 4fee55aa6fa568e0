"""KNS's own solution of a recorded SITL flight, replayed offline with another configuration
(issue 17: tuning the dead reckoning without flying again).

    python -m sim_link.sitl_replay DIR [--config FILE] [--set KEY=VALUE ...]

DIR is one flight of :mod:`sim_link.sitl` (``DIR/series.json``, the daemon's recording
``DIR/rec``, its config ``DIR/kns.toml``). Every recorded input chunk goes through the
daemon's own pipeline (:func:`kns_service.replay.replay_session`) with ``--config`` (default:
the config flown) plus ``--set`` overrides (``fusion.filter.drag.enabled=true``: TOML values
under dotted keys); the solutions, at the receive time of the chunk that made them (the
monotonic clock of the flight, the truth's too), replace KNS's GLOBAL_POSITION_INT in the
series, and :func:`sim_link.sitl_report.analyse_flight` gives the figures. With the flown
config they match the live ones to the difference between the solution at each output
and the one ArduPilot forwarded to the ground station (same data, its arrival time).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tomllib
from pathlib import Path

from kns_service.config import parse_config_text

from .sitl_report import analyse_flight, table


def _set(doc: dict, dotted: str, value) -> None:
    """``a.b.c`` into nested tables; a number indexes an array of tables (``input.0.kinds``)."""
    keys = dotted.split(".")
    for k in keys[:-1]:
        doc = doc[int(k)] if isinstance(doc, list) else doc.setdefault(k, {})
    doc[keys[-1]] = value


def _toml_value(text: str):
    return tomllib.loads(f"v = {text}")["v"]


def _dump(doc: dict, prefix: str = "") -> str:
    """TOML text of a config dict (tables, arrays of tables, scalars, arrays)."""
    lines, subs = [], []
    for k, v in doc.items():
        if isinstance(v, dict):
            subs.append((k, v))
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v:
                lines.append(f"\n[[{prefix}{k}]]\n" + _dump(item, f"{prefix}{k}."))
        else:
            lines.append(f"{k} = {json.dumps(v)}")
    text = "\n".join(x for x in lines if not x.startswith("\n[[")) + "\n"
    text += "".join(x for x in lines if x.startswith("\n[["))
    for k, v in subs:
        text += f"\n[{prefix}{k}]\n" + _dump(v, f"{prefix}{k}.")
    return text


def config_text(flight: Path, config: Path | None, overrides: list[str]) -> str:
    doc = tomllib.loads((config or flight / "kns.toml").read_text())
    doc.pop("recorder", None)
    for o in overrides:
        key, _, value = o.partition("=")
        _set(doc, key.strip(), _toml_value(value.strip()))
    return _dump(doc)


def replay_flight(flight: Path, config: Path | None = None, overrides=()) -> dict:
    from kns_service.app import NavPipeline
    from kns_service.recorder import RecordType, parse_input_flags, read_session, session_files, ReadStats
    flight = Path(flight)
    rec = json.loads((flight / "series.json").read_text())
    text = config_text(flight, config, list(overrides))
    cfg = parse_config_text(text, str(flight / "replay.toml"))
    und = cfg.output.geoid_undulation_m
    rows = []

    def on_solution(t_s, sol):
        if sol.valid:
            rows.append((t_s, 0, round(math.degrees(sol.lat_rad) * 1e7),
                         round(math.degrees(sol.lon_rad) * 1e7), round((sol.h_m - und) * 1e3),
                         *(round(v * 100) for v in sol.v_n_mps)))

    pipe = NavPipeline(cfg, on_solution=on_solution)
    first = session_files(flight / "rec")[0]
    for r in read_session(first, ReadStats()):
        if r.type is RecordType.INPUT:
            lag_ms, outputs = parse_input_flags(r.flags)
            pipe.on_chunk(r.link, r.payload, r.t_s, lag_ms=lag_ms, outputs=outputs)
    # 10 Hz like the GLOBAL_POSITION_INT the ground station recorded
    thinned, last = [], -math.inf
    for row in rows:
        if row[0] - last >= 0.099:
            thinned.append(row)
            last = row[0]
    rec["series"]["kns_gpi"] = thinned
    res = analyse_flight(rec, "", pipe.stats())
    res["_record"] = rec
    res["replay_config"] = text
    res["notices"] = [n for n in getattr(pipe.core, "notices", [])][-40:]
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_link.sitl_replay", description=__doc__.split("\n")[0])
    p.add_argument("flight", type=Path)
    p.add_argument("--config", type=Path)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--full", action="store_true", help="print every figure, not the row")
    p.add_argument("--series", type=Path, help="write the series with the replayed solution here")
    args = p.parse_args(argv)
    res = replay_flight(args.flight, args.config, args.set)
    rec = res.pop("_record")
    if args.series:
        args.series.write_text(json.dumps(rec))
    row = table({res["variant"]: res})
    own = {k: v for k, v in row.items() if k.startswith("KNS")}
    out = res if args.full else {"kns": own, "outage": res["estimates"]["kns"].get("outage"),
                                  "landed": res["estimates"]["kns"].get("landed"),
                                  "with_gnss": res["estimates"]["kns"].get("with_gnss")}
    print(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
