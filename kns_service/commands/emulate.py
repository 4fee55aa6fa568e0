"""``kns emulate``: the UDP device emulator (``sim_link.emulator``) — plays a scenario's
IMU, GNSS and RVS as the flight controller (or as the devices' own serial frames), answers
the daemon as the flight controller, scores its outputs against truth and writes
``OUT/report.json`` and ``OUT/errors.png``. Also home of the live status line and the
summary table that ``kns demo`` shows."""
from __future__ import annotations

import asyncio
import math
import signal
import sys
import time
from pathlib import Path

DEFAULT_TARGET = "udpout:127.0.0.1:14550"
MODE_ORDER = ("align", "inertial", "gnss", "rvs", "unknown")


def _fmt(x, spec=".1f", none="-") -> str:
    return none if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


class StatusPrinter:
    """Prints :class:`sim_link.emulator.EmulatorStatus` as one line: rewritten in place on a
    terminal, or a new line every ``every_s`` wall seconds otherwise."""

    def __init__(self, stream=None, *, every_s: float = 5.0, clock=time.monotonic):
        self.stream = stream or sys.stdout
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every_s = every_s
        self._clock = clock
        self._last = -math.inf
        self._width = 0

    @staticmethod
    def line(st) -> str:
        """The status as text: phase, time, mode, current errors, rates in and out."""
        live = st.live.get("global_position_int") or st.live.get("odometry") or {}
        odo = st.live.get("odometry") or {}
        t = "-" if st.t_motion_s is None else f"{st.t_motion_s:+.0f}"
        end = st.t_end_s - st.motion_start_s
        rates = " ".join(f"{name} {_fmt(st.sent_hz.get(key), '.0f' if key != 'gnss' else '.1f')}"
                         for name, key in (("IMU", "imu"), ("GNSS", "gnss"), ("RVS", "rvs")))
        outs = " ".join(f"{short} {_fmt(st.received_hz.get(name), '.0f')}"
                        for short, name in (("ODOM", "ODOMETRY"), ("GPI", "GLOBAL_POSITION_INT")))
        return (f"[{st.phase}] t {t}/{end:.0f} s  mode {st.mode:<8} "
                f"err h {_fmt(live.get('pos_h_m'))} m v {_fmt(live.get('pos_v_m'))} m "
                f"dv {_fmt(live.get('vel_mps'), '.2f')} m/s att {_fmt(odo.get('att_deg'), '.2f')} deg "
                f"q {_fmt(odo.get('quality'), 'd')} | sent Hz: {rates} | daemon Hz: {outs} | x{st.speedup:g}")

    def __call__(self, st) -> None:
        text = self.line(st)
        if self.tty:
            pad = max(self._width - len(text), 0)
            self.stream.write("\r" + text + " " * pad)
            self._width = len(text)
            self.stream.flush()
            return
        now = self._clock()
        if now - self._last >= self.every_s:
            self._last = now
            print(text, file=self.stream, flush=True)

    def finish(self) -> None:
        """End the rewritten line (terminal only)."""
        if self.tty and self._width:
            self.stream.write("\n")
            self.stream.flush()


def mode_durations(report: dict) -> dict[str, float]:
    """Simulated seconds spent in each mode the daemon announced (STATUSTEXT)."""
    changes = [(m["t_s"], m["mode"]) for m in report.get("modes", []) if m.get("t_s") is not None]
    end = report.get("t_played_s") or 0.0
    out: dict[str, float] = {}
    for i, (t, mode) in enumerate(changes):
        t_next = changes[i + 1][0] if i + 1 < len(changes) else end
        out[mode] = out.get(mode, 0.0) + max(t_next - max(t, 0.0), 0.0)
    return out


def summary_lines(report: dict) -> list[str]:
    """The accuracy summary of an emulator report as text lines (a table per output)."""
    lines: list[str] = []
    durations = mode_durations(report)
    t0 = report.get("motion_start_s", 0.0)
    modes = " -> ".join(f"{m['mode']} ({m['t_s'] - t0:+.0f} s)" for m in report.get("modes", [])
                        if m.get("t_s") is not None)
    lines.append(f"scenario {report['scenario']} seed {report['seed']}, x{report['speedup']:g} "
                 f"({report['protocol']}), {report.get('t_played_s', 0.0):.0f} s simulated in "
                 f"{_fmt(report.get('wall_s'), '.0f')} s wall; times from the start of motion")
    lines.append(f"modes (STATUSTEXT): {modes or 'none announced'}")
    dist = report.get("distance_after_gnss_loss_m")
    if dist is not None:
        lines.append(f"distance flown after GNSS loss: {dist / 1000.0:.1f} km")
    for source, title in (("global_position_int", "GLOBAL_POSITION_INT"), ("odometry", "ODOMETRY")):
        sc = report.get("scores", {}).get(source)
        if not sc:
            continue
        lines.append("")
        lines.append(f"{title} against truth (RMS / max; position error NED magnitude):")
        head = (f"  {'mode':<9}{'time s':>8}{'n':>7}  {'horiz m':>15}  {'vert m':>15}  {'vel m/s':>13}"
                f"  {'att deg':>11}")
        lines.append(head)
        groups = [(m, sc["by_mode"][m]) for m in MODE_ORDER if m in sc["by_mode"]]
        groups += [(m, g) for m, g in sc["by_mode"].items() if m not in MODE_ORDER]
        groups.append(("all", sc["all"]))
        for mode, g in groups:
            dur = durations.get(mode) if mode != "all" else report.get("t_played_s", 0.0) - t0

            def rm(k, spec):
                return f"{_fmt(g[k]['rms'], spec)} / {_fmt(g[k]['max'], spec)}"
            lines.append(f"  {mode:<9}{_fmt(dur, '.0f'):>8}{g['pos_h_m']['n']:>7}  {rm('pos_h_m', '.1f'):>15}  "
                         f"{rm('pos_v_m', '.1f'):>15}  {rm('vel_mps', '.2f'):>13}  {rm('att_deg', '.2f'):>11}")
        fin = sc["all"]["pos_max_paper_m"]
        s = sc["all"]
        if fin:
            lines.append(f"  largest position error (signed, x=N y=Up z=E): "
                         f"x {fin['x']:+.1f} m, y {fin['y']:+.1f} m, z {fin['z']:+.1f} m")
        if s.get("nees_pos_mean") is not None:
            lines.append(f"  mean NEES vs reported covariance (3 dof, ideal 3): position "
                         f"{_fmt(s['nees_pos_mean'], '.2f')}, velocity {_fmt(s['nees_vel_mean'], '.2f')}")
    ck = report.get("checks", {}).get("odometry")
    if ck and report.get("received", {}).get("ODOMETRY"):
        lines.append("")
        lines.append(f"ODOMETRY fields: frame_id {ck['frame_id']}, child {ck['child_frame_id']}, "
                     f"estimator_type {ck['estimator_type']}, quality {ck['quality_min']}..{ck['quality_max']}, "
                     f"resets {len(ck['reset_counter_changes'])}, covariance not PD "
                     f"{ck['pose_cov_not_pd']}/{ck['vel_cov_not_pd']}")
    reqs = report.get("stream_requests", [])
    if reqs:
        asked = ", ".join(f"{r['message']} {_fmt(r['requested_hz'], '.0f')} Hz {r['result']}" for r in reqs[:8])
        lines.append(f"stream requests answered: {len(reqs)} ({asked}{', ...' if len(reqs) > 8 else ''})")
    lines += origin_lines(report)
    rx = report.get("received", {})
    if rx:
        lines.append("received from the daemon: " + ", ".join(f"{k} {v}" for k, v in rx.items()))
    return lines


def origin_lines(report: dict) -> list[str]:
    """The origin and home the daemon set on the emulated flight controller, and its
    simulated reboots, as text lines."""
    lines = []
    cmds = report.get("commands", [])
    origins = [c for c in cmds if c.get("message") == "SET_GPS_GLOBAL_ORIGIN"]
    if origins:
        o = origins[-1]
        lines.append(f"origin set by the daemon (SET_GPS_GLOBAL_ORIGIN, echoed): {o['lat_e7'] * 1e-7:.7f} deg, "
                     f"{o['lon_e7'] * 1e-7:.7f} deg, {o['alt_mm'] * 1e-3:.1f} m MSL, {len(origins)} time(s)")
    homes = [c for c in cmds if c.get("name") == "MAV_CMD_DO_SET_HOME"]
    if homes:
        lines.append(f"home set by the daemon (MAV_CMD_DO_SET_HOME): {len(homes)} time(s), {homes[-1]['result']}")
    for r in report.get("reboots", []):
        t = r.get("t_s")
        lines.append(f"simulated autopilot reboot at {'-' if t is None else f'{t:.0f}'} s "
                     f"({r['gap_s']:g} s of silence)")
    return lines


def _config_from_args(args):
    from sim_link.emulator import EmulatorConfig

    host, port = args.bind
    return EmulatorConfig(
        scenario=args.scenario, seed=args.seed, protocol=args.protocol, speedup=args.speedup,
        target_url=args.target, bind_host=host, bind_port=port, imu_url=args.imu_url,
        rvs_url=args.rvs_url, gnss_url=args.gnss_url, duration_s=args.duration, ground_hold_s=args.ground_hold,
        wait_peer_s=args.wait_peer, linger_s=args.linger, **fc_behaviour(args))


def fc_behaviour(args) -> dict:
    """EmulatorConfig keys of the flight controller's behaviour options (refusals, reboot)."""
    return {"refuse_streams": tuple(args.refuse), "reboot_at_s": args.reboot_at,
            "reboot_gap_s": args.reboot_gap}


def add_common_options(p, *, speedup: float, wait_peer_s: float) -> None:
    """The options ``kns emulate`` and ``kns demo`` share: the scenario's clocks and seed,
    the wait for the daemon, the flight controller's behaviour (refusals, a reboot)."""
    from . import argtypes

    lo, hi = argtypes.SPEEDUP_RANGE
    p.add_argument("--speedup", type=argtypes.speedup, default=speedup,
                   help=f"device clocks K times faster, {lo:g} to {hi:g} (default {speedup:g})")
    p.add_argument("--seed", type=argtypes.seed, default=1,
                   help=f"0 to {argtypes.SEED_MAX} (default 1)")
    p.add_argument("--wait-peer", type=argtypes.number(0.0, 3600.0, unit="s"), default=wait_peer_s,
                   help=f"wall seconds to wait for the daemon's HEARTBEAT before flying "
                        f"(default {wait_peer_s:g})")
    p.add_argument("--refuse", action="append", default=[], metavar="MESSAGE",
                   type=argtypes.mavlink_message,
                   help="deny SET_MESSAGE_INTERVAL for MESSAGE (e.g. DISTANCE_SENSOR); repeatable")
    p.add_argument("--reboot-at", type=argtypes.number(0.0, 1e6, unit="s"), default=None,
                   metavar="S",
                   help="simulate a flight-controller reboot S simulated seconds into the flight")
    p.add_argument("--reboot-gap", type=argtypes.number(0.0, 3600.0, lo_open=True, unit="s"),
                   default=5.0, metavar="S",
                   help="flight-controller seconds of silence of the reboot (default 5)")


async def run_emulator(cfg, out_dir: Path, printer: StatusPrinter | None):
    """Run one emulator flight with SIGINT/SIGTERM ending it early; write the report.
    Returns (report, json path, png path)."""
    from sim_link.emulator import Emulator

    emu = Emulator(cfg, on_status=printer)
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, emu.stop)
        except (NotImplementedError, RuntimeError):
            pass
    try:
        report = await emu.run()
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.remove_signal_handler(sig)
            except (NotImplementedError, RuntimeError):
                pass
        if printer is not None:
            printer.finish()
    js, png = emu.write_report(out_dir, report)
    return report, js, png


def run_emulate(args) -> int:
    from sim_link.emulator import PeerTimeout

    cfg = _config_from_args(args)
    printer = None if args.quiet else StatusPrinter()
    print(f"kns emulate: {cfg.scenario.name} x{cfg.speedup:g} over {cfg.protocol}, flight controller "
          f"{cfg.bind_host}:{cfg.bind_port} -> {cfg.target_url}", flush=True)
    try:
        report, js, png = asyncio.run(run_emulator(cfg, args.out, printer))
    except PeerTimeout as exc:
        print(f"kns emulate: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"kns emulate: cannot open the links: {exc}", file=sys.stderr)
        return 1
    print("\n".join(summary_lines(report)))
    print(f"report: {js}\nplot:   {png}")
    return 0


def register(sub) -> None:
    from . import argtypes

    p = sub.add_parser("emulate", help="UDP device emulator acting as the flight controller; scores the outputs")
    p.add_argument("--scenario", required=True, type=argtypes.scenario,
                   help="scenario name (config/scenarios) or TOML file")
    p.add_argument("--target", default=DEFAULT_TARGET, type=argtypes.link_url,
                   help=f"the daemon's flight-controller link (default {DEFAULT_TARGET})")
    p.add_argument("--protocol", choices=("mavlink", "serial-frames"), default="mavlink")
    p.add_argument("--out", type=argtypes.out_dir, default=Path("out/emulate"), help="report directory")
    p.add_argument("--duration", type=argtypes.number(0.0, 1e6, lo_open=True, unit="s"), default=None,
                   help="simulated seconds to play (default: all)")
    p.add_argument("--bind", type=argtypes.host_port, default=("127.0.0.1", 14551),
                   help="the flight controller's own UDP address HOST:PORT (default 127.0.0.1:14551)")
    p.add_argument("--imu-url", default="udpout:127.0.0.1:14560", type=argtypes.link_url,
                   help="serial-frames: KNS IMU frames")
    p.add_argument("--rvs-url", default="udpout:127.0.0.1:14561", type=argtypes.link_url,
                   help="serial-frames: KNS RVS frames")
    p.add_argument("--gnss-url", default="udpout:127.0.0.1:14562", type=argtypes.link_url,
                   help="serial-frames: UBX NAV-PVT")
    p.add_argument("--ground-hold", type=argtypes.number(0.0, 3600.0, unit="s"), default=None,
                   help="stationary seconds before motion (default: the scenario's alignment window)")
    p.add_argument("--linger", type=argtypes.number(0.0, 600.0, unit="s"), default=1.0,
                   help="wall seconds to listen after the last sample")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    add_common_options(p, speedup=1.0, wait_peer_s=30.0)
    p.set_defaults(func=run_emulate)
