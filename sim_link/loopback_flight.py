"""One flight of the real daemon (``kns run``, a subprocess) against the emulator over
loopback UDP, optionally through the fault proxy (:mod:`sim_link.faults`): what the fault
matrix test, the load and the soak benchmarks run.

The daemon's configuration is ``config/loopback.toml`` with its ports moved to free ones
and the given overrides merged in (a nested dict: ``{"health": {"log_period_s": 1.0}}``);
it writes every counter to a stats file at its clean exit (SIGTERM). ``sample_rss``
samples the daemon's resident memory (psutil) every ``rss_period_s`` wall seconds.
Nothing happens at import.
"""
from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from kns_service.configschema import merge_tables, shipped_dir

from .emulator import Emulator, EmulatorConfig
from .faults import FaultProxy

LOOPBACK = shipped_dir() / "loopback.toml"
LOOPBACK_PORTS = {"fc": 14550, "imu": 14560, "rvs": 14561, "gnss": 14562}


def fault_flight_scenario(motion_s: float | None = None):
    """paper-rvs shortened (the fault matrix's flight): its vehicle, sensors and terrain, a
    take-off run to 45 m/s and alternating 90 deg turns and cruise, GNSS all along;
    ``motion_s`` of motion (the plan cut to the segments that end within it, cruise after
    them), None: the whole plan (240 s)."""
    from dataclasses import replace

    from .scenario import load_scenario
    from .trajectory import Segment
    scn = load_scenario("paper-rvs")
    turns = (Segment("turn", bank_deg=30.0, heading_change_deg=90.0), Segment("cruise", duration_s=10.0),
             Segment("turn", bank_deg=30.0, heading_change_deg=-90.0), Segment("cruise", duration_s=10.0))
    segs = (Segment("accelerate", to_speed_mps=45.0, duration_s=20.0),) + turns * 4
    if motion_s is not None:
        # duration_s only pads a shorter plan: keep the segments that end within motion_s
        ends = [t1 for _, _, t1 in replace(scn.trajectory, segment=segs).build().segment_times]
        segs = segs[:max(1, sum(t1 <= motion_s for t1 in ends[:len(segs)]))]
    traj = replace(scn.trajectory, segment=segs, duration_s=1.0 if motion_s is None else motion_s,
                   heading_deg=0.0)
    tl = replace(scn.timeline, gnss_on_s=0.0, gnss_lost_s=None)
    return replace(scn, name="paper-rvs-faults", trajectory=traj, timeline=tl)


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port free on ``host`` now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    return "[" + ", ".join(_toml_value(x) for x in v) + "]"


def to_toml(data: dict, prefix: str = "") -> str:
    """TOML text of a nested dict of scalars, lists, tables and lists of tables."""
    scalars = [f"{k} = {_toml_value(v)}" for k, v in data.items()
               if not isinstance(v, dict) and not (isinstance(v, list) and v and isinstance(v[0], dict))]
    out = [("[" + prefix + "]\n" if prefix and scalars else "") + "".join(s + "\n" for s in scalars)]
    for k, v in data.items():
        key = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            out.append(to_toml(v, key))
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for t in v:
                out.append(f"[[{key}]]\n" + "".join(f"{a} = {_toml_value(b)}\n" for a, b in t.items()))
    return "\n".join(x for x in out if x)


def loopback_config(ports: dict[str, int], overrides: dict | None = None) -> dict:
    """config/loopback.toml (a dict) on ``ports`` (input name -> UDP port) with overrides."""
    data = tomllib.loads(LOOPBACK.read_text())
    for inp in data["input"]:
        host = inp["url"].rsplit(":", 1)[0]
        inp["url"] = f"{host}:{ports[inp['name']]}"
    return merge_tables(data, overrides or {})


@dataclass
class FlightResult:
    """What one flight produced."""

    report: dict
    stats: dict
    log: str
    returncode: int | None
    emulator: Emulator
    proxy: FaultProxy | None
    rss_mb: list[tuple[float, float]] = field(default_factory=list)   # (wall s, RSS MB)
    cpu_s: float | None = None                                         # daemon CPU time


class DaemonProcess:
    """``kns run --config FILE --stats FILE`` as a subprocess, logging to a file."""

    def __init__(self, workdir: Path, config: dict, name: str = "kns") -> None:
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.config_path = self.workdir / f"{name}.toml"
        self.config_path.write_text(to_toml(config))
        self.stats_path = self.workdir / f"{name}-stats.json"
        self.log_path = self.workdir / f"{name}.log"
        self.proc: subprocess.Popen | None = None

    def start(self) -> subprocess.Popen:
        env = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen([sys.executable, "-m", "kns_service.cli", "run", "--config",
                                      str(self.config_path), "--stats", str(self.stats_path)],
                                     stdout=self._log, stderr=subprocess.STDOUT, env=env)
        return self.proc

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 20.0) -> int | None:
        """Send ``sig`` and wait; SIGKILL after ``timeout_s``. The exit code."""
        p = self.proc
        if p is not None and p.poll() is None:
            p.send_signal(sig)
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        self._log.close()
        return None if p is None else p.returncode

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def stats(self) -> dict:
        return json.loads(self.stats_path.read_text()) if self.stats_path.exists() else {}


async def _sample_rss(pid: int, period_s: float, out: list, cpu: list) -> None:
    import psutil
    p = psutil.Process(pid)
    t0 = time.monotonic()
    while True:
        try:
            out.append((time.monotonic() - t0, p.memory_info().rss / 2**20))
            t = p.cpu_times()
            cpu[:] = [t.user + t.system]
        except psutil.Error:
            return
        await asyncio.sleep(period_s)


def fly(scenario, workdir: Path, *, speedup: float, hold_s: float, faults=(), seed: int = 2,
        overrides: dict | None = None, timeout_s: float = 120.0, rss_period_s: float = 0.0,
        stop_signal: int = signal.SIGTERM, emulator_cls=Emulator, ports: dict | None = None,
        on_daemon=None, **emu_kwargs) -> FlightResult:
    """Fly ``scenario`` with the daemon; the proxy is put in when a fault needs it. The
    daemon is stopped with ``stop_signal`` after the flight (SIGKILL: a crash). ``ports``:
    the daemon's input ports (name -> UDP port; default free ones); ``on_daemon(proc)`` is
    called with the daemon's Popen once started (e.g. to starve it)."""
    ports = ports or {k: free_udp_port() for k in LOOPBACK_PORTS}
    daemon = DaemonProcess(workdir, loopback_config(ports, overrides))
    proxy_faults = tuple(f for f in faults if f.where == "proxy")
    emu_faults = tuple(f for f in faults if f.where == "emulator")
    rss: list = []
    cpu: list = []
    proc = daemon.start()
    if on_daemon is not None:
        on_daemon(proc)

    async def main():
        proxy = None
        target = ("127.0.0.1", ports["fc"])
        holder: dict = {}
        if proxy_faults:
            proxy = FaultProxy(target, proxy_faults, seed=seed,
                               sim_time=lambda: holder["emu"].motion_time_s())
            await proxy.open()
            target = proxy.local_address
        emu = emulator_cls(EmulatorConfig(
            scenario=scenario, seed=seed, speedup=speedup, target_url=f"udpout:{target[0]}:{target[1]}",
            bind_port=free_udp_port(), ground_hold_s=hold_s, wait_peer_s=40.0, require_peer=True,
            linger_s=0.5, faults=emu_faults, **emu_kwargs))
        holder["emu"] = emu
        sampler = (asyncio.create_task(_sample_rss(proc.pid, rss_period_s, rss, cpu))
                   if rss_period_s > 0 else None)
        try:
            report = await asyncio.wait_for(emu.run(), timeout_s)
        finally:
            if sampler is not None:
                sampler.cancel()
            if proxy is not None:
                proxy.close()
        return emu, proxy, report

    try:
        emu, proxy, report = asyncio.run(main())
    finally:
        rc = daemon.stop(stop_signal)
    return FlightResult(report=report, stats=daemon.stats(), log=daemon.log(), returncode=rc,
                        emulator=emu, proxy=proxy, rss_mb=rss, cpu_s=cpu[0] if cpu else None)
