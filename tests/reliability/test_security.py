"""Security of the daemon's links, with the real daemon (``kns run``, a subprocess), real
UDP sockets on 127.0.0.1 and pymavlink's own encoder and signer:

- MAVLink 2 signing: the key comes from a file; a key file readable by group or others
  makes ``kns run`` refuse to start (exit 2, the key and the fix named); with signing
  required, unsigned frames, frames signed with another key and replayed signed frames are
  rejected and counted; the daemon's own frames on that link are signed with the key.
- Inputs are accepted only from the configured system/component ids (counted otherwise).
- The daemon's sockets are bound only to the configured addresses.
- The systemd unit's hardening, scored by ``systemd-analyze security --offline=yes`` where
  the tool exists, and its directives read statically everywhere.
"""
from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_link.loopback_flight import DaemonProcess, LOOPBACK, free_udp_port, loopback_config, to_toml

pytestmark = pytest.mark.skipif(not LOOPBACK.exists(), reason="config/loopback.toml missing")

ROOT = Path(__file__).resolve().parents[2]
KEY = bytes(range(1, 33))
UNIT = ROOT / "systemd" / "kns.service"


def _key_file(path: Path, mode: int) -> Path:
    path.write_text(KEY.hex() + "\n")
    path.chmod(mode)
    return path


def _config(key_file: Path, ports: dict) -> dict:
    return loopback_config(ports, {"input": [
        {"name": "fc", "url": f"udp:127.0.0.1:{ports['fc']}", "protocol": "mavlink", "fc": True,
         "mavlink": {"allowed_systems": [1], "allowed_components": [1],
                     "signing_key_file": str(key_file), "require_signing": True}}]})


def test_world_readable_key_file_refuses_to_start(tmp_path):
    key = _key_file(tmp_path / "mavlink.key", 0o644)
    cfg = tmp_path / "kns.toml"
    cfg.write_text(to_toml(_config(key, {k: free_udp_port() for k in ("fc", "imu", "rvs", "gnss")})))
    res = subprocess.run([sys.executable, "-m", "kns_service.cli", "run", "--config", str(cfg)], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2, res.stderr
    assert "input[0].mavlink.signing_key_file" in res.stderr and "readable by group or others" in res.stderr
    assert f"chmod 600 {key}" in res.stderr


def _mav(system: int, key: bytes | None, component: int = 1):
    m = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    if key is not None:
        m.signing.secret_key, m.signing.link_id, m.signing.sign_outgoing = key, 0, True
        m.signing.timestamp = int((time.time() - 1_420_070_400) * 1e5)
    return m


def test_signing_source_ids_and_bind_addresses(tmp_path):
    key = _key_file(tmp_path / "mavlink.key", 0o600)
    ports = {k: free_udp_port() for k in ("fc", "imu", "rvs", "gnss")}
    daemon = DaemonProcess(tmp_path, _config(key, ports))
    proc = daemon.start()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.2)
    target = ("127.0.0.1", ports["fc"])
    try:
        deadline = time.monotonic() + 30
        while "warm-up:" not in daemon.log() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert proc.poll() is None, daemon.log()

        # the daemon's sockets: only on the configured addresses and ports
        bound = {(c.laddr.ip, c.laddr.port) for c in psutil.Process(proc.pid).net_connections(kind="inet")}
        assert bound == {("127.0.0.1", ports["fc"])}, bound          # the one configured input

        def ask(m, n=5, ts0=0):       # TIMESYNC requests: the daemon answers the accepted ones
            frames = []
            for k in range(n):
                frames.append(m.timesync_encode(0, ts0 + k + 1).pack(m))
                m.seq = (m.seq + 1) % 256
            for f in frames:
                sock.sendto(f, target)
                time.sleep(0.01)
            return frames

        ask(_mav(1, None), ts0=100)                      # unsigned
        ask(_mav(1, bytes(32)), ts0=200)                 # signed with another key
        ask(_mav(2, KEY), ts0=300)                       # signed, but another system
        ask(_mav(1, KEY, component=5), ts0=400)          # signed, another component
        good = ask(_mav(1, KEY), ts0=500)                # signed right: accepted
        sock.sendto(good[-1], target)                    # a replay of a signed frame
        answers = []
        rx = _mav(1, KEY)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and len([a for a in answers if a.get_type() == "TIMESYNC"]) < 5:
            try:
                data = sock.recv(4096)
            except TimeoutError:
                continue
            for msg in rx.parse_buffer(data) or []:
                answers.append(msg)
    finally:
        rc = daemon.stop()
        sock.close()
    assert rc == 0, daemon.log()[-2000:]
    codecs = daemon.stats()["codecs"]
    assert codecs["fc"].get("unsigned") == 5
    assert codecs["fc"].get("bad_signature") == 5 + 1              # another key; the replay
    assert codecs["fc"].get("bad_source") == 10                    # system 2; component 5
    assert codecs["fc/TIMESYNC"]["accepted"] == 5
    log = daemon.log()
    for reason in ("unsigned", "bad_signature", "bad_source"):
        assert re.search(rf"fc: rejected \d+ \({reason}\)", log), reason
    # our answers (and HEARTBEATs) on that link are signed with the key, verified by pymavlink
    ts = [a for a in answers if a.get_type() == "TIMESYNC"]
    assert sorted(a.ts1 for a in ts) == [501, 502, 503, 504, 505]
    assert answers and all(a.get_signed() for a in answers), [a.get_type() for a in answers]


def _unit() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in UNIT.read_text().splitlines():
        if "=" in line and not line.lstrip().startswith("#"):
            k, _, v = line.partition("=")
            out.setdefault(k.strip(), []).append(v.strip())
    return out


def test_unit_hardening_directives():
    d = _unit()
    want = {"ProtectSystem": "strict", "ProtectHome": "true", "PrivateTmp": "true",
            "NoNewPrivileges": "true", "CapabilityBoundingSet": "", "RestrictSUIDSGID": "true",
            "ProtectKernelTunables": "true", "ProtectKernelModules": "true", "ProtectControlGroups": "true",
            "RestrictNamespaces": "true", "LockPersonality": "true", "SystemCallArchitectures": "native",
            "DevicePolicy": "closed", "UMask": "0077"}
    for key, value in want.items():
        assert d.get(key) == [value], (key, d.get(key))
    assert d["RestrictAddressFamilies"] == ["AF_UNIX AF_INET AF_INET6"]
    assert d["SystemCallFilter"] == ["@system-service"] and d["User"] == ["kns"]
    assert all(v.startswith("char-tty") for v in d["DeviceAllow"])


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_security(tmp_path):
    unit = tmp_path / "kns.service"
    unit.write_text(UNIT.read_text())
    res = subprocess.run(["systemd-analyze", "security", "--offline=yes", "--no-pager", str(unit)],
                         capture_output=True, text=True, timeout=60, env={**os.environ, "SYSTEMD_COLORS": "0"})
    m = re.search(r"Overall exposure level for kns\.service: ([0-9.]+) (\w+)", res.stdout)
    assert m, res.stdout[-2000:] + res.stderr
    assert float(m.group(1)) <= 2.0 and m.group(2) == "OK", m.group(0)
    for directive in ("PrivateTmp=", "NoNewPrivileges=", "ProtectSystem=", "RestrictSUIDSGID="):
        line = next(ln for ln in res.stdout.splitlines() if directive in ln)
        assert line.lstrip().startswith("✓"), line
