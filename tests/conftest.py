"""Shared fixtures: seeded generators, the shipped scenarios' truth trajectories, the
fixed loopback ports of `kns demo`."""
import os
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # before numpy: see kns_service/cli.py
import socket
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
SHARED_DATA = ROOT.parent / "shared" / "data"


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def paper_gnss_trajectory():
    from sim_link.scenario import load_scenario
    return load_scenario("paper-gnss").trajectory.build()


# the daemon's ports in config/loopback*.toml and the emulator's own (EmulatorConfig.bind_port)
DEMO_PORTS = (14550, 14551, 14560, 14561, 14562)


def _udp_port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


@pytest.fixture
def demo_ports_free():
    """Waits (up to 4 min) until no other `kns demo` on this machine (another worktree's,
    say) holds the fixed loopback ports a demo listens on; fails saying so otherwise."""
    deadline = time.monotonic() + 240.0
    while True:
        busy = [p for p in DEMO_PORTS if not _udp_port_free(p)]
        if not busy:
            return
        if time.monotonic() > deadline:
            pytest.fail(f"UDP ports {busy} on 127.0.0.1 stay taken by another process: "
                        "kns demo needs them")
        time.sleep(2.0)
