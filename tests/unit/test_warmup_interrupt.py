"""A signal during the daemon's synchronous warm-up is acted on at once.

GIVEN an App and a synchronous piece of start-up work that would run for 5 s (the warm-up
on a loaded machine: the event loop, and with it asyncio's signal handlers, wait for it)
WHEN SIGINT arrives 0.2 s into it
THEN the work stops within a second, the daemon is asked to stop with the signal's name as
the reason, and the previous signal handler is back afterwards.
"""
from __future__ import annotations

import os
import signal
import threading
import time

from kns_service.app import App
from kns_service.config import parse_config_text

CONFIG = """
[[input]]
name = "fc"
url = "udp:127.0.0.1:0"
fc = true
kinds = ["imu"]
"""


def test_sigint_stops_the_warm_up_at_once():
    app = App(parse_config_text(CONFIG))
    before = signal.getsignal(signal.SIGINT)
    ran = []

    def work():
        t0 = time.monotonic()
        while time.monotonic() - t0 < 5.0:
            sum(range(1000))                       # pure Python, like the warm-up
        ran.append("to the end")

    timer = threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    t0 = time.monotonic()
    app._interruptible(work)
    elapsed = time.monotonic() - t0
    timer.join()
    assert elapsed < 1.0 and not ran, elapsed
    assert app._stop_reason == "received SIGINT"
    assert signal.getsignal(signal.SIGINT) is before
