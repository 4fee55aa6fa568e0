"""argparse ``type=`` functions: every command-line argument is checked while the command
line is parsed, before any work starts. A fault is an ``ArgumentTypeError`` saying what
was expected and what was given; ``kns`` prints it as one line naming the argument, exit
status 2 (:class:`kns_service.cli.Parser`)."""
from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

from ..configschema import ConfigError, shipped_or_path

SEED_MAX = 2**32 - 1        # every seed a numpy generator (and the legacy RandomState) takes
SPEEDUP_RANGE = (0.01, 1000.0)
"""Device clocks K times faster than the wall clock: the emulator's flight-controller clock
(uint32 ms since boot in SYSTEM_TIME) reaches its limit after 4.3e6 / K wall seconds."""


def _bad(text: str, expected: str):
    return argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")


def integer(lo: int, hi: int):
    """An integer in [lo, hi]."""
    def parse(text: str) -> int:
        try:
            value = int(text, 10)
        except ValueError:
            raise _bad(text, f"an integer in [{lo}, {hi}]") from None
        if not lo <= value <= hi:
            raise _bad(text, f"an integer in [{lo}, {hi}]")
        return value
    return parse


def number(lo: float, hi: float, *, lo_open: bool = False, unit: str = ""):
    """A finite number in [lo, hi] (``lo_open``: in (lo, hi]); ``unit`` for the message."""
    form = f"a number in {'(' if lo_open else '['}{lo:g}, {hi:g}]{' ' + unit if unit else ''}"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise _bad(text, form) from None
        if not (math.isfinite(value) and (lo < value if lo_open else lo <= value) and value <= hi):
            raise _bad(text, form)
        return value
    return parse


seed = integer(0, SEED_MAX)
speedup = number(*SPEEDUP_RANGE)


def out_dir(text: str) -> Path:
    """A directory that exists and is writable, or can be created (its nearest existing
    ancestor is a writable directory); nothing is created here."""
    p = Path(text)
    if p.exists():
        if not p.is_dir():
            raise argparse.ArgumentTypeError(f"{p} exists and is not a directory; expected an "
                                             "output directory")
        existing = p
    else:
        existing = p.parent
        while not existing.exists() and existing != existing.parent:
            existing = existing.parent
        if not existing.is_dir():
            raise argparse.ArgumentTypeError(f"cannot create {p}: {existing} is not a directory")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"cannot write in {existing}; expected a writable "
                                         "output directory")
    return p


def out_file(text: str) -> Path:
    """A file that can be written: not a directory, in a directory :func:`out_dir` takes."""
    p = Path(text)
    if p.is_dir():
        raise argparse.ArgumentTypeError(f"{p} is a directory; expected a file name")
    out_dir(str(p.parent))
    return p


def _shipped(kind: str, what: str):
    """A shipped name of ``kind`` or an existing file (returned as given)."""
    def parse(text: str) -> str:
        try:
            p = shipped_or_path(text, kind, what)
        except ConfigError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        if not p.is_file():
            raise argparse.ArgumentTypeError(f"{p}: {'is not a file' if p.exists() else 'no such file'}")
        return text
    return parse


imu_profile = _shipped("imu_profiles", "IMU profile")
daemon_config = _shipped("", "daemon configuration")


def scenario(text: str):
    """A :class:`sim_link.scenario.Scenario` by shipped name or TOML file, loaded and
    checked here."""
    from sim_link.scenario import load_scenario
    try:
        return load_scenario(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def link_url(text: str) -> str:
    """A link URL as the daemon's inputs take it (``udpout:HOST:PORT`` ...)."""
    from ..config import url_problem
    problem = url_problem(text)
    if problem:
        raise argparse.ArgumentTypeError(problem)
    return text


def host_port(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (PORT in [0, 65535]; HOST may be empty: 127.0.0.1) -> (host, port)."""
    host, _, port = text.rpartition(":")
    if not port.isdigit() or int(port) > 65535:
        raise _bad(text, "HOST:PORT with PORT in [0, 65535]")
    return host.strip("[]") or "127.0.0.1", int(port)


def mavlink_message(text: str) -> str:
    """The name of a MAVLink message (``DISTANCE_SENSOR``)."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink
    names = {cls.msgname for cls in mavlink.mavlink_map.values()}
    if text not in names:
        raise _bad(text, "a MAVLink message name such as DISTANCE_SENSOR or OPTICAL_FLOW")
    return text
