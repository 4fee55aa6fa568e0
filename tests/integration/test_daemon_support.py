"""Helpers of the daemon integration tests (no tests here): a short simulated flight, the
daemon as a real subprocess (``python -m kns_service.cli run``) with a real unix datagram
socket as NOTIFY_SOCKET, and a paced UDP sender that also collects what comes back."""
from __future__ import annotations

import os
import select
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

ROOT = Path(__file__).resolve().parents[2]
PACE_LAG_S = 1.0      # device s the daemon may lag before send_paced holds the flight (a loaded machine)


def free_udp_port() -> int:
    """An unused UDP port on 127.0.0.1."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def short_flight(*, duration_s: float = 160.0, gnss_lost_s: float | None = 120.0,
                 seed: int = 3, rvs: bool = True, hold_s: float = 40.0):
    """paper-rvs vehicle: ``hold_s`` at rest (alignment), then its first segments; GNSS from
    the start, lost for good at ``gnss_lost_s``; RVS throughout."""
    from sim_link.scenario import load_scenario
    from sim_link.stream import SimulatedFlight
    from sim_link.trajectory import Segment

    scn = load_scenario("paper-rvs")
    segs = (Segment("hold", duration_s=hold_s),) + scn.trajectory.segment[:5]
    tl = replace(scn.timeline, gnss_on_s=0.0, gnss_lost_s=gnss_lost_s, rvs_on_s=0.0)
    scn = replace(scn, trajectory=replace(scn.trajectory, segment=segs, duration_s=duration_s,
                                          heading_deg=120.0), timeline=tl)
    return SimulatedFlight(scn, seed=seed, rvs=rvs)


@dataclass
class NotifyListener:
    """A unix datagram socket standing in for systemd's NOTIFY_SOCKET."""

    path: Path
    messages: list[str] = field(default_factory=list)

    def __post_init__(self):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(self.path))
        self.sock.setblocking(False)

    def poll(self) -> list[str]:
        while True:
            try:
                self.messages.append(self.sock.recv(4096).decode())
            except BlockingIOError:
                return self.messages

    def wait_for(self, text: str, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if any(text in m for m in self.poll()):
                return True
            select.select([self.sock], [], [], 0.05)
        return False

    def close(self):
        self.sock.close()


class DaemonProcess:
    """``kns run`` in a subprocess with NOTIFY_SOCKET, a stats file and captured logs."""

    def __init__(self, config_text: str, tmp: Path, *, watchdog_usec: int = 1_000_000):
        self.tmp = tmp
        self.config = tmp / "kns.toml"
        self.config.write_text(config_text)
        self.stats = tmp / "stats.json"
        self.log = tmp / "daemon.log"
        self.notify = NotifyListener(tmp / "notify.sock")
        env = dict(os.environ, NOTIFY_SOCKET=str(self.notify.path),
                   WATCHDOG_USEC=str(watchdog_usec), PYTHONUNBUFFERED="1")
        env.pop("WATCHDOG_PID", None)
        self._log_file = open(self.log, "w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "kns_service.cli", "run", "--config", str(self.config),
             "--stats", str(self.stats)], cwd=ROOT, env=env, stdout=self._log_file,
            stderr=subprocess.STDOUT)

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        if not self.notify.wait_for("READY=1", timeout_s):
            self.kill()
            raise AssertionError("daemon never sent READY=1:\n" + self.log.read_text())

    def terminate(self, timeout_s: float = 15.0) -> int:
        self.proc.send_signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError("daemon did not stop on SIGTERM:\n" + self.log.read_text())
        self.notify.poll()
        self._log_file.close()
        return rc

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        self.notify.close()


def send_paced(frames, dest: tuple[str, int], speedup: float, sock: socket.socket | None = None,
               t_first_s: float | None = None, on_idle=None, pace_lag_s: float | None = PACE_LAG_S):
    """Send ``(t_s, bytes)`` frames to ``dest`` at ``t_s / speedup`` after the start, from
    ``sock`` (non-blocking); returns ``(t_recv_mono_s, datagram)`` of everything received
    meanwhile and ``(t_send_mono_s)`` of every frame. ``on_idle()`` is called while waiting
    (e.g. to read the notify socket like systemd does). ``pace_lag_s``: hold the frames
    while the daemon's newest ODOMETRY (stamped on the frames' clock: time_base "fusion")
    is more than this many device s behind (a loaded machine slows the flight, up to 2 s
    at a time); None: never."""
    own = sock is None
    if own:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    got, sent_at = [], []
    parser = mavlink.MAVLink(None)
    newest = [None, 0]                        # the daemon's newest ODOMETRY (s), datagrams parsed

    def peer_s():
        for _, data in got[newest[1]:]:
            for m in parser.parse_buffer(data) or []:
                if m.get_type() == "ODOMETRY":
                    newest[0] = max(newest[0] or 0.0, m.time_usec * 1e-6)
        newest[1] = len(got)
        return newest[0]
    t0 = time.monotonic() - (t_first_s or frames[0][0]) / speedup
    for t_s, frame in frames:
        held = 0.0
        while True:
            wait = t0 + t_s / speedup - time.monotonic()
            lag = None if pace_lag_s is None or peer_s() is None else t_s - newest[0]
            if wait <= 0 and not (lag is not None and lag > pace_lag_s and held < 2.0):
                break
            step = min(wait, 0.005) if wait > 0 else 0.005
            if wait <= 0:                     # pacing: the whole schedule moves
                t0 += step
                held += step
            r, _, _ = select.select([sock], [], [], step)
            if r:
                _drain(sock, got)
            if on_idle is not None:
                on_idle()
        sock.sendto(frame, dest)
        sent_at.append(time.monotonic())
    end = time.monotonic() + 0.3
    while time.monotonic() < end:
        if select.select([sock], [], [], 0.02)[0]:
            _drain(sock, got)
    if own:
        sock.close()
    return got, sent_at


def receive_until(sock: socket.socket, got: list, done, timeout_s: float, on_idle=None) -> bool:
    """Keep receiving into ``got`` until ``done(got)`` or ``timeout_s``; whether it was done."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if done(got):
            return True
        if select.select([sock], [], [], 0.02)[0]:
            _drain(sock, got)
        if on_idle is not None:
            on_idle()
    return done(got)


def last_odometry_time_s(got) -> float:
    """time_usec (s) of the newest ODOMETRY in the received datagrams (-inf if none)."""
    mav = mavlink.MAVLink(None)
    for _, data in reversed(got[-50:]):
        for m in reversed(mav.parse_buffer(data) or []):
            if m.get_type() == "ODOMETRY":
                return m.time_usec / 1e6
    return -float("inf")


def _drain(sock, got) -> None:
    while True:
        try:
            data = sock.recv(65536)
        except BlockingIOError:
            return
        got.append((time.monotonic(), data))


def decode(datagrams):
    """``(t_recv, MAVLink message)`` of received datagrams (pymavlink, CRC checked)."""
    mav = mavlink.MAVLink(None)
    out = []
    for t, data in datagrams:
        for m in mav.parse_buffer(data) or []:
            out.append((t, m))
    return out


def truth_ned(sim, t_s: np.ndarray, origin):
    """Truth NED position (m) from ``origin`` (lat_rad, lon_rad, h_m), NED velocity and
    body-frame velocity at the times ``t_s``."""
    from kns_service.nav import earth
    from kns_service.nav.attitude import euler_to_dcm

    st = sim.traj.state_at(np.asarray(t_s, float))
    p = earth.ned_offset_m(st.lat_rad, st.lon_rad, st.h_m, *origin)
    C_nb = euler_to_dcm(st.euler_rad)
    v_b = np.einsum("tji,tj->ti", C_nb, st.v_n_mps)
    return p, st.v_n_mps, v_b, st
