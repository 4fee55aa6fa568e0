"""Start-up benchmark: `kns run --config config/loopback.toml` (ports moved to free ones) as
systemd would start it, timed from the process start to its READY=1 on $NOTIFY_SOCKET, and
from SIGTERM to its exit. Prints one JSON object.

Repeated ``RUNS`` times: the first run may pay for numba's cache being written (a fresh
install); the later ones are what a restart costs. Target (issue 14): READY within 3 s on an
idle machine. The load average is printed with the figures.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sim_link.loopback_flight import LOOPBACK_PORTS, free_udp_port, loopback_config, to_toml  # noqa: E402

RUNS = 4
TIMEOUT_S = 60.0
TARGET_READY_S = 3.0


def one_start(config: Path, notify_path: str) -> dict:
    """Times (s) to READY and from SIGTERM to exit of one daemon start."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(notify_path)
    sock.settimeout(TIMEOUT_S)
    env = dict(os.environ, NOTIFY_SOCKET=notify_path)
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "kns_service.cli", "run", "--config", str(config)],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ready = None
    try:
        while ready is None:
            msg = sock.recv(4096).decode()
            if "READY=1" in msg.split("\n"):
                ready = time.monotonic() - t0
        t1 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        proc.wait(TIMEOUT_S)
        stop = time.monotonic() - t1
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sock.close()
        os.unlink(notify_path)
    return {"ready_s": round(ready, 3), "stop_s": round(stop, 3), "exit_code": proc.returncode}


def main() -> None:
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "kns.toml"
        config.write_text(to_toml(loopback_config({k: free_udp_port() for k in LOOPBACK_PORTS})))
        runs = [one_start(config, str(Path(tmp) / f"notify{k}.sock")) for k in range(RUNS)]
    later = [r["ready_s"] for r in runs[1:]]
    print(json.dumps({
        "benchmark": "startup", "runs": runs,
        "ready_s_first": runs[0]["ready_s"], "ready_s_restart_max": max(later),
        "target_ready_s": TARGET_READY_S, "met": max(later) <= TARGET_READY_S,
        "machine": {"cpus": os.cpu_count(), "load_avg_before": [round(x, 2) for x in load_before],
                    "load_avg_after": [round(x, 2) for x in os.getloadavg()]}}))


if __name__ == "__main__":
    main()
