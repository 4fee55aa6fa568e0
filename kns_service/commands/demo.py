"""``kns demo``: the main job on an embedded default. Starts the daemon (``kns run --config
CONFIG``, a subprocess: by default the shipped configuration the scenario names, its
``daemon_config``: ``config/loopback.toml`` for ``paper-rvs``) and the device emulator (in
this process) on loopback UDP, flies ``paper-rvs`` ten times faster than real time (about
two minutes), shows a live status line, and ends with the accuracy summary against truth,
the path of the plot and its own verdict: ``PASS`` with its figures, or exit status 1 with
a one-line reason when the daemon's solution fails its bounds (ODOMETRY's horizontal RMS
error against truth beyond ``--max-rms-h``, or its mean position NEES beyond
``--max-nees``: a covariance that understates the error), or when the daemon is not there,
does not start, or fails."""
from __future__ import annotations

import asyncio
import importlib.util
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from ..configschema import ConfigError, shipped_or_path

EXIT_NO_DAEMON = 3
EXIT_FAILED = 1


def daemon_missing(config: Path) -> str | None:
    """Why the daemon cannot be started, or None when it can."""
    if importlib.util.find_spec("kns_service.commands.run") is None:
        return "the daemon (kns run, kns_service/commands/run.py) is not built yet"
    if not config.exists():
        return f"the loopback configuration {config} does not exist"
    return None


def terrain_note(daemon_cfg, config: Path, scn) -> str | None:
    """A warning when the daemon's flat terrain (``daemon_cfg``, loaded from ``config``) is
    not the scenario's (its radar heights would then be off by the difference), else None."""
    terrain = daemon_cfg.fusion.terrain
    want = scn.rvs.terrain_elevation_m
    if terrain.grid_file or abs(terrain.elevation_m - want) < 0.5:
        return None
    return (f"note: the daemon's terrain ({terrain.elevation_m:g} m, [fusion.terrain] in {config.name}) is not "
            f"the scenario's ({want:g} m): its radar-altitude aiding will be off by "
            f"{want - terrain.elevation_m:+g} m")


def fc_target(cfg, config: Path) -> str:
    """The emulator's target: the flight-controller link of the daemon's configuration
    ``cfg`` (loaded from ``config``; ``udp:HOST:PORT`` there is ``udpout:HOST:PORT`` here)."""
    name = cfg.output_link
    url = cfg.input(name).url if name else "udp:127.0.0.1:14550"
    scheme, _, rest = url.partition(":")
    if scheme != "udp":
        raise ConfigError(f"{config}: the flight-controller link must listen on UDP (udp:HOST:PORT), got {url!r}")
    return "udpout:" + rest


class Daemon:
    """``kns run --config CONFIG`` as a subprocess, its log in ``log_path``."""

    def __init__(self, config: Path, log_path: Path, stats_path: Path):
        self.cmd = [sys.executable, "-m", "kns_service.cli", "run", "--config", str(config),
                    "--stats", str(stats_path)]
        self.log_path = log_path
        self.stats_path = stats_path
        self.proc: subprocess.Popen | None = None
        self._log = None

    def start(self) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "wb")
        env = dict(os.environ)
        env.pop("NOTIFY_SOCKET", None)
        self.proc = subprocess.Popen(self.cmd, stdout=self._log, stderr=subprocess.STDOUT, env=env,
                                     start_new_session=True)

    def exited(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM, then SIGKILL after ``timeout_s``; the exit status."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
        if self._log is not None:
            self._log.close()
        return self.proc.returncode

    def log_tail(self, lines: int = 15) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


async def _fly(cfg, daemon: Daemon, printer):
    """Run the emulator; end it early if the daemon dies. (report, emulator, daemon died)"""
    from sim_link.emulator import Emulator

    emu = Emulator(cfg, on_status=printer)
    died = False

    async def watch():
        nonlocal died
        while True:
            await asyncio.sleep(0.5)
            if daemon.exited() is not None:
                died = True
                emu.stop()
                return

    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, emu.stop)
    watcher = asyncio.create_task(watch())
    try:
        report = await emu.run()
    finally:
        watcher.cancel()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        printer.finish()
    return report, emu, died


def autopilot_lines(stats_path: Path) -> list[str]:
    """The daemon's side of the autopilot conversation (from its stats file) as text lines:
    each stream asked, its answer, ack round trip and measured rate; the origin."""
    import json
    try:
        ap = json.loads(Path(stats_path).read_text()).get("autopilot")
    except (OSError, ValueError):
        return []
    if not ap:
        return []
    c = ap["counters"]
    streams = ", ".join(
        f"{name} {s['requested_hz']:g} Hz {s['state']}"
        + (f" ({s['ack_rtt_ms']:.1f} ms)" if s.get("ack_rtt_ms") is not None else "")
        + (f" {s['measured_hz']:.0f} Hz measured" if isinstance(s.get("measured_hz"), float)
           and s["measured_hz"] == s["measured_hz"] else "")
        for name, s in ap["streams"].items())
    return [f"daemon's autopilot link ({ap['target'] or 'no autopilot heard'}): {streams or 'no streams asked'}",
            f"  acks {c['acks_accepted']} accepted / {c['acks_refused']} refused, {c['retries']} retries, "
            f"{c['no_ack']} unanswered; reboots {c['reboots']}; origin {ap['origin']['state']} "
            f"(sent {c['origin_sent']}, confirmed {c['origin_confirmed']}); low-rate reports {c['rates_low']}"]


def verdict(report: dict, *, max_rms_h_m: float, max_nees: float) -> tuple[bool, str]:
    """(passed, one line) of the daemon's ODOMETRY against truth: its horizontal RMS error
    (m) and mean position NEES (3 dof) against their bounds."""
    sc = report.get("scores", {}).get("odometry")
    if not report.get("completed"):
        return False, "the flight did not complete"
    if not sc or not sc["all"]["pos_h_m"]["n"]:
        return False, "no ODOMETRY from the daemon was scored"
    a = sc["all"]
    rms, n = a["pos_h_m"]["rms"], a["pos_h_m"]["n"]
    nees = a.get("nees_pos_mean")
    figures = (f"ODOMETRY horizontal RMS {rms:.1f} m (bound {max_rms_h_m:g} m), mean position "
               f"NEES {'-' if nees is None else f'{nees:.2f}'} (bound {max_nees:g}), {n} scored")
    if not rms <= max_rms_h_m:
        return False, f"horizontal RMS error {rms:.1f} m exceeds {max_rms_h_m:g} m; {figures}"
    if nees is None or not nees <= max_nees:
        return False, (f"the daemon's covariance understates its error (mean position NEES "
                       f"{'-' if nees is None else f'{nees:.1f}'} > {max_nees:g}); {figures}")
    return True, figures


def _gnss_plan(tl) -> str:
    """The scenario's GNSS timeline in words (seconds of flight)."""
    out = f"GNSS from {tl.gnss_on_s:.0f} s"
    out += "".join(f", out {o.start_s:.0f}-{o.start_s + o.duration_s:.0f} s"
                   for o in tl.gnss_outage)
    if tl.gnss_lost_s is not None:
        out += f", lost for good at {tl.gnss_lost_s:.0f} s, then radar altimeter + Doppler"
    return out


def run_demo(args) -> int:
    from sim_link.emulator import EmulatorConfig, PeerTimeout

    from ..config import load_config
    from .emulate import StatusPrinter, fc_behaviour, summary_lines

    scn = args.scenario
    config = shipped_or_path(args.config or scn.daemon_config, "", "daemon configuration").resolve()
    why = daemon_missing(config)
    if why:
        print(f"kns demo: cannot run: {why}. The demo flies the emulator against the real daemon "
              "and will not fake it.", file=sys.stderr)
        return EXIT_NO_DAEMON
    out = Path(args.out)
    daemon_cfg = load_config(config)
    emu_cfg = EmulatorConfig(scenario=scn, seed=args.seed, speedup=args.speedup,
                             target_url=fc_target(daemon_cfg, config),
                             wait_peer_s=args.wait_peer, require_peer=True, linger_s=1.0,
                             **fc_behaviour(args))
    hold = scn.initial.alignment_s if scn.trajectory.speed_mps == 0.0 else 0.0
    flight_s = scn.trajectory.duration_s + hold
    print(f"KNS demo: the daemon (kns run --config {config}) and the device emulator on loopback UDP.\n"
          f"Flying {scn.name}: {hold:.0f} s on the ground, then {scn.trajectory.duration_s:.0f} s of flight "
          f"({_gnss_plan(scn.timeline)}) at x{args.speedup:g}: about "
          f"{flight_s / args.speedup / 60:.1f} min.", flush=True)
    note = terrain_note(daemon_cfg, config, scn)
    if note:
        print(note, flush=True)
    daemon = Daemon(config, out / "daemon.log", out / "daemon_stats.json")
    t0 = time.monotonic()
    daemon.start()
    printer = StatusPrinter(every_s=5.0)
    try:
        report, emu, died = asyncio.run(_fly(emu_cfg, daemon, printer))
    except PeerTimeout as exc:
        rc = daemon.stop()
        print(f"kns demo: {exc}; daemon exit status {rc}. Its log ({daemon.log_path}):\n{daemon.log_tail()}",
              file=sys.stderr)
        return EXIT_FAILED
    except OSError as exc:
        daemon.stop()
        print(f"kns demo: cannot open the emulator's links ({exc}); is another demo running?", file=sys.stderr)
        return EXIT_FAILED
    rc = daemon.stop()
    js, png = emu.write_report(out, report)
    print()
    print("\n".join(summary_lines(report)))
    print("\n".join(autopilot_lines(daemon.stats_path)))
    print(f"\nreport: {js}\nplot:   {png}\ndaemon log: {daemon.log_path} (exit status {rc})")
    print(f"wall time {time.monotonic() - t0:.0f} s")
    if note:
        print(note)
    if died:
        print(f"kns demo: the daemon exited during the flight (status {rc}). Its log:\n{daemon.log_tail()}",
              file=sys.stderr)
        return EXIT_FAILED
    ok, line = verdict(report, max_rms_h_m=args.max_rms_h, max_nees=args.max_nees)
    if not ok:
        print(f"kns demo: FAIL: {line}", file=sys.stderr)
        return EXIT_FAILED
    print(f"PASS: {line}")
    return 0


def register(sub) -> None:
    from . import argtypes
    from .emulate import add_common_options

    p = sub.add_parser("demo", help="the daemon and the emulator on loopback: paper-rvs at x10, scored live")
    p.add_argument("--scenario", default="paper-rvs", type=argtypes.scenario,
                   help="scenario name or TOML file (default paper-rvs)")
    p.add_argument("--config", type=argtypes.daemon_config, default=None,
                   help="the daemon's configuration, a shipped name or a file (default: the "
                        "scenario's daemon_config, loopback for paper-rvs)")
    p.add_argument("--out", type=argtypes.out_dir, default=Path("out/demo"), help="report, plot and daemon log")
    add_common_options(p, speedup=10.0, wait_peer_s=90.0)
    p.add_argument("--max-rms-h", type=argtypes.number(0.0, 1e6, lo_open=True, unit="m"), default=30.0,
                   metavar="M", help="fail when ODOMETRY's horizontal RMS error exceeds this (m, default 30)")
    p.add_argument("--max-nees", type=argtypes.number(0.0, 1e6, lo_open=True), default=10.0,
                   help="fail when ODOMETRY's mean position NEES exceeds this (3 dof, ideal "
                        "3; default 10)")
    p.set_defaults(func=run_demo)
