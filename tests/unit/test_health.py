"""Health: sd_notify over real unix datagram sockets (path and abstract), the watchdog
period from WATCHDOG_USEC, source loss and recovery, the log line pieces."""
from __future__ import annotations

import os
import socket

from kns_service.health import HealthMonitor, SdNotify, format_rates, format_rejections


def _listen(address):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(address)
    s.settimeout(1.0)
    return s


def test_sd_notify_over_a_socket_path(tmp_path):
    path = str(tmp_path / "notify")
    sock = _listen(path)
    n = SdNotify({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "4000000", "WATCHDOG_PID": str(os.getpid())})
    assert n.watchdog_period_s == 2.0
    n.ready("mode=align")
    n.watchdog(10.0)
    n.watchdog(11.0)                                       # within half the period: no ping
    n.watchdog(12.0)
    n.status("mode=gnss\nvalid")
    n.stopping()
    got = [sock.recv(1024).decode() for _ in range(5)]
    assert got == ["READY=1\nSTATUS=mode=align", "WATCHDOG=1", "WATCHDOG=1", "STATUS=mode=gnss valid",
                   "STOPPING=1\nSTATUS=stopping"]
    n.close()
    sock.close()


def test_sd_notify_abstract_socket_and_disabled():
    name = f"kns-test-{os.getpid()}"
    sock = _listen("\0" + name)
    n = SdNotify({"NOTIFY_SOCKET": "@" + name})
    n.ready()
    assert sock.recv(100) == b"READY=1"
    assert n.watchdog_period_s is None                      # no WATCHDOG_USEC
    off = SdNotify({})
    assert not off.enabled and not off.notify("READY=1")
    other = SdNotify({"NOTIFY_SOCKET": "@" + name, "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"})
    assert other.watchdog_period_s is None                  # meant for another process
    sock.close()


def test_sd_notify_survives_a_missing_socket(tmp_path):
    n = SdNotify({"NOTIFY_SOCKET": str(tmp_path / "gone")})
    assert not n.notify("READY=1") and n.errors == 1


def test_source_loss_and_recovery():
    h = HealthMonitor(source_timeout_s=1.0)
    assert h.update({"fc/IMU": {"accepted": 10}}, 0.0) == []
    assert h.update({"fc/IMU": {"accepted": 110}}, 1.0) == []
    assert h.rates() == {"fc/IMU": 100.0}
    assert h.update({"fc/IMU": {"accepted": 110, "crc": 2}}, 1.5) == []
    assert h.period_rejections == {"fc/IMU": {"crc": 2}}
    assert h.update({"fc/IMU": {"accepted": 110, "crc": 2}}, 2.1) == [("fc/IMU", "lost")]
    assert h.lost_sources() == ["fc/IMU"]
    assert h.update({"fc/IMU": {"accepted": 111, "crc": 2}}, 2.5) == [("fc/IMU", "back")]
    assert format_rates({"b": 1.0, "a": 100.0}) == "a=100.0Hz b=1.0Hz"
    assert format_rejections({}) == "none"
    assert format_rejections({"x": {"crc": 1}}) == "x:crc=1"
