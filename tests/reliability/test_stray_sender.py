"""A stray sender on the flight-controller port: random bytes and HEARTBEATs of a foreign
system at about 1 kHz for 15 s, from another port, while the emulator flies.

GIVEN the fault matrix's flight at x10 (the emulated flight controller is system 1, the
daemon's FC link allows system 1 only)
WHEN another socket sends the daemon's FC port random datagrams and HEARTBEATs of system 42
THEN not one datagram goes back to it; every foreign frame is counted (bad_source) and
the random bytes too (garbage_bytes); the reply peer never moved from the flight
controller, whose outputs kept coming and kept their accuracy.
"""
from __future__ import annotations

import random
import socket
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_link.loopback_flight import LOOPBACK, LOOPBACK_PORTS, fault_flight_scenario, free_udp_port, fly

pytestmark = pytest.mark.skipif(not LOOPBACK.exists(), reason="config/loopback.toml missing")

STRAY_S = 15.0
STRAY_HZ = 1000.0
START_DELAY_S = 4.0          # wall s: the daemon is up and flying


class Stray(threading.Thread):
    """Sends to the daemon's FC port from its own socket; keeps what comes back."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.port = port
        self.sent = {"heartbeat": 0, "random": 0, "random_bytes": 0}
        self.received: list[bytes] = []

    def run(self) -> None:
        rng = random.Random(7)
        mav = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        sock.setblocking(False)
        time.sleep(START_DELAY_S)
        target = ("127.0.0.1", self.port)
        t0 = time.monotonic()
        k = 0
        while (now := time.monotonic()) - t0 < STRAY_S:
            if k % 2:
                sock.sendto(mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                                 0, 0, 0).pack(mav), target)
                mav.seq = (mav.seq + 1) % 256
                self.sent["heartbeat"] += 1
            else:
                junk = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 80)))
                sock.sendto(junk, target)
                self.sent["random"] += 1
                self.sent["random_bytes"] += len(junk)
            k += 1
            try:
                while True:
                    self.received.append(sock.recv(4096))
            except BlockingIOError:
                pass
            time.sleep(max(0.0, t0 + k / STRAY_HZ - time.monotonic()))
        time.sleep(1.0)                      # anything still on its way back
        try:
            while True:
                self.received.append(sock.recv(4096))
        except BlockingIOError:
            pass
        sock.close()


def test_a_stray_sender_gets_nothing_and_moves_nothing(tmp_path):
    ports = {k: free_udp_port() for k in LOOPBACK_PORTS}
    stray = Stray(ports["fc"])
    stray.start()
    r = fly(fault_flight_scenario(), tmp_path, speedup=5.0, hold_s=12.0, ports=ports,
            overrides={"fusion": {"alignment": {"static_s": 10.0}},
                       "output": {"global_position_rate_hz": 50.0}}, timeout_s=300.0, pace_lag_s=1.0)
    stray.join(STRAY_S + 10.0)
    assert r.returncode == 0, r.log[-3000:]
    assert r.report["completed"]
    assert stray.sent["heartbeat"] > 0.4 * STRAY_S * STRAY_HZ        # it really was ~1 kHz
    # not one datagram back to the stray sender
    assert stray.received == []
    # every foreign frame and the junk counted; the peer is still the flight controller
    fc = r.stats["codecs"]["fc"]
    assert fc.get("bad_source", 0) >= stray.sent["heartbeat"], fc
    assert fc.get("garbage_bytes", 0) > 0.5 * stray.sent["random_bytes"], fc
    assert r.stats["transports"]["fc"]["peer_changes"] == 1
    # the flight controller kept its outputs, at their accuracy
    rows = r.emulator.scorer.series("global_position_int")
    t_m = rows[:, 0] - 12.0
    during = (t_m > 30.0) & (t_m < 90.0)
    assert during.sum() > 300
    assert np.nanmax(rows[during, 1]) < 3.0
