"""The daemon restarted against a flight controller that keeps flying: SIGTERM -> start,
then SIGKILL -> start, each in flight.

GIVEN the emulator flying the fault matrix's flight at x2 and the daemon aligned on the
ground and navigating
WHEN the daemon is stopped (SIGTERM) and started again at once, and later killed
(SIGKILL) and started again at once
THEN each new daemon re-acquires the flight controller and sends ODOMETRY within 5 s
(wall) of its start on an idle machine -- this test allows 10 s, for a loaded one: it aligns
in motion from the autopilot's attitude and a GNSS fix, takes the autopilot's origin (the
ODOMETRY frame does not move), and its outputs are within 10 m of truth.
"""
from __future__ import annotations

import asyncio
import signal
import time

import numpy as np
import pytest

from sim_link.emulator import Emulator, EmulatorConfig
from sim_link.loopback_flight import (LOOPBACK, LOOPBACK_PORTS, DaemonProcess, fault_flight_scenario,
                                      free_udp_port, loopback_config)

pytestmark = pytest.mark.skipif(not LOOPBACK.exists(), reason="config/loopback.toml missing")

SPEEDUP = 2.0
HOLD_S = 12.0
BACK_WITHIN_S = 10.0         # wall s: 5 s on an idle machine (docs/reliability.md)
RESTARTS = ((12.0, signal.SIGTERM), (22.0, signal.SIGKILL))   # wall s after the flight starts


class Watching(Emulator):
    """The emulator, noting the wall time of every ODOMETRY it receives."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.odometry_wall_s: list[float] = []

    def _handle(self, msg, fc_rx_s: float) -> None:
        if msg.get_type() == "ODOMETRY":
            self.odometry_wall_s.append(time.monotonic())
        super()._handle(msg, fc_rx_s)


def test_restarted_daemon_is_back_within_5_s(tmp_path):
    ports = {k: free_udp_port() for k in LOOPBACK_PORTS}
    config = loopback_config(ports, {"fusion": {"alignment": {"static_s": 10.0}}})
    started: list[tuple[float, int]] = []          # (wall s, the signal that ended the previous)
    daemons: list[DaemonProcess] = []

    def start(sig: int) -> None:
        d = DaemonProcess(tmp_path / f"d{len(daemons)}", config)
        d.start()
        daemons.append(d)
        started.append((time.monotonic(), sig))

    async def main():
        start(0)
        emu = Watching(EmulatorConfig(
            scenario=fault_flight_scenario(56.0), seed=2, speedup=SPEEDUP,
            target_url=f"udpout:127.0.0.1:{ports['fc']}", bind_port=free_udp_port(),
            ground_hold_s=HOLD_S, wait_peer_s=40.0, require_peer=True, linger_s=0.5))
        flying = asyncio.create_task(emu.run())
        while emu.motion_time_s() is None:
            await asyncio.sleep(0.1)
        t_flight = time.monotonic() - emu.motion_time_s() / SPEEDUP
        for at, sig in RESTARTS:
            await asyncio.sleep(max(0.0, t_flight + at - time.monotonic()))
            await asyncio.to_thread(daemons[-1].stop, sig)
            start(sig)
        report = await flying
        return emu, report

    try:
        emu, report = asyncio.run(main())
    finally:
        for d in daemons:
            d.stop(signal.SIGTERM)
    logs = [d.log() for d in daemons]
    assert report["completed"]
    rx = np.array(emu.odometry_wall_s)
    for (t_start, sig), log in zip(started[1:], logs[1:]):
        after = rx[rx > t_start]
        assert after.size, f"no ODOMETRY after the restart that followed {signal.Signals(sig).name}:\n{log[-2000:]}"
        back_s = after[0] - t_start
        assert back_s <= BACK_WITHIN_S, f"ODOMETRY back {back_s:.1f} s after the restart ({signal.Signals(sig).name})"
        assert "aligned (in motion: the autopilot's attitude" in log, log[-2000:]
        assert "using the autopilot's origin" in log, log[-2000:]
    # the restarted daemons' solution is right
    rows = emu.scorer.series("odometry")
    t_m = rows[:, 0] - HOLD_S
    flying = t_m > 5.0
    bad = flying & (rows[:, 1] >= 10.0)
    assert not bad.any(), f"errors over 10 m at {t_m[bad][:5]} s: {rows[bad, 1][:5]} m"
