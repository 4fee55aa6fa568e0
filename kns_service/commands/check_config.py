"""``kns check-config FILE``: validate a daemon configuration, and what ``kns run`` would
meet opening its inputs (host names that do not resolve, two inputs on one UDP address).

Exit status 0 when valid (a summary is printed; a serial device missing now is a warning
on stderr: the daemon opens it when it appears), 2 when the file cannot be read, is not
UTF-8 text or not TOML, or any key is unknown, of the wrong type or out of range: one line
naming the file, the key path and the expected form."""
from __future__ import annotations

import sys
from pathlib import Path


def summary(cfg) -> str:
    """A few lines describing a valid configuration."""
    lines = [f"{cfg.source}: valid"]
    for i in cfg.inputs:
        role = " [flight controller]" if i.fc else ""
        lines.append(f"  input {i.name}: {i.protocol} on {i.url}, kinds {', '.join(i.fused_kinds) or 'none'}, "
                     f"clock {i.clock_domain}{role}")
    o = cfg.output
    lines.append(f"  outputs on {cfg.output_link or '(none)'} as {o.system_id}/{o.component_id}: "
                 f"ODOMETRY {o.odometry_rate_hz:g} Hz {o.odometry_frame}/BODY_FRD "
                 f"{o.estimator_type}, GLOBAL_POSITION_INT {o.global_position_rate_hz:g} Hz, "
                 f"GPS_INPUT {o.gps_input_rate_hz:g} Hz, time base {o.time_base}")
    if cfg.output_link:
        from ..autopilot import describe
        lines.append(f"  {describe(cfg)}")
    r = cfg.recorder
    lines.append(f"  recorder: {'on, ' + r.path if r.enabled else 'off'}")
    return "\n".join(lines)


def check(args) -> int:
    from ..config import check_links, load_config

    cfg = load_config(args.file)
    for warning in check_links(cfg):
        print(f"kns check-config: warning: {warning}", file=sys.stderr)
    if not args.quiet:
        print(summary(cfg))
    return 0


def register(sub) -> None:
    p = sub.add_parser("check-config", help="validate a daemon configuration file")
    p.add_argument("file", type=Path)
    p.add_argument("--quiet", "-q", action="store_true", help="no summary, exit status only")
    p.set_defaults(func=check)
