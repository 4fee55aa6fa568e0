"""Fault injection for the emulator and the daemon: a plan of faults, each active in a
window of simulated time, applied at two places.

- **Field level** (:class:`SampleFaults`, called by the emulator before it encodes a
  sample): NaN/inf fields, out-of-range values, time stamps going back or jumping ahead,
  a GNSS position step (spoofing-like), a GNSS drag-off (spoofing), GNSS velocity frozen, an RVS value stuck, an IMU
  gap, a device (the GNSS receiver) disconnected and reconnected.
- **Byte level** (:class:`FaultProxy`, a loopback UDP proxy between the emulator playing
  the flight controller and the daemon's flight-controller link): packet drop,
  duplication, reordering, delay jitter, bursts, garbage bytes, CRC corruption, loss of
  the whole link (both directions).

A plan is a list of :class:`Fault` (from a dict or a TOML file with ``[[fault]]`` tables,
validated like every KNS config: a bad key raises ``ConfigError`` naming it). Times are
simulated seconds from the start of motion (the emulator's ground hold is not counted);
``p`` is the fraction of packets or samples affected within the window; ``value`` the
kind's magnitude (its unit in :data:`FAULT_KINDS`). Random choices come from an injected
seed. Nothing happens at import.
"""
from __future__ import annotations

import asyncio
import math
import random
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from drivers.samples import GnssFix, ImuSample
from kns_service.configschema import build, load_toml, param

from .sensors.spoofer import GnssThreat

EARTH_RADIUS_M = 6_371_000.0      # for converting the position step (m) to latitude
SUPPRESSED = object()             # SampleFaults.apply: the sample is not sent

# kind -> (where it is applied, the meaning of ``value``)
FAULT_KINDS: dict[str, tuple[str, str]] = {
    "drop": ("proxy", "-"),
    "duplicate": ("proxy", "-"),
    "reorder": ("proxy", "-"),
    "jitter": ("proxy", "largest extra delay, wall s"),
    "burst": ("proxy", "wall s the datagrams are held, then released at once"),
    "garbage": ("proxy", "-"),
    "crc": ("proxy", "-"),
    "fc_link_loss": ("proxy", "-"),
    "imu_nan": ("emulator", "-"),
    "gnss_nan": ("emulator", "-"),
    "rvs_inf": ("emulator", "-"),
    "imu_out_of_range": ("emulator", "specific force, m/s^2"),
    "gnss_out_of_range": ("emulator", "GNSS height, m"),
    "timestamp_back": ("emulator", "s the time stamps go back"),
    "timestamp_jump": ("emulator", "s the time stamps jump ahead"),
    "gnss_step": ("emulator", "north position offset, m"),
    "gnss_vel_frozen": ("emulator", "-"),
    "gnss_drag_off": ("emulator", "spoofed offset's final rate towards east, m/s "
                                  "(reached at 0.5 m/s^2; position and velocity agree)"),
    "rvs_stuck": ("emulator", "-"),
    "imu_gap": ("emulator", "-"),
    "device_disconnect": ("emulator", "-"),
}


@dataclass(frozen=True)
class Fault:
    """One fault: ``kind`` active from ``start_s`` for ``duration_s`` (simulated s from the
    start of motion), on a fraction ``p`` of the packets/samples, magnitude ``value``."""

    kind: str = param(choices=tuple(FAULT_KINDS))
    start_s: float = param(min=0.0, unit="s", doc="simulated s from the start of motion")
    duration_s: float = param(min=0.0, unit="s")
    p: float = param(1.0, min=0.0, max=1.0, doc="fraction of packets/samples affected")
    value: float = param(0.0, doc="magnitude, unit per kind (sim_link.faults.FAULT_KINDS)")

    @property
    def where(self) -> str:
        """``proxy`` or ``emulator``."""
        return FAULT_KINDS[self.kind][0]

    def active(self, t_s: float | None) -> bool:
        """Whether simulated time ``t_s`` (s of motion) is inside the window."""
        return t_s is not None and self.start_s <= t_s < self.start_s + self.duration_s


@dataclass(frozen=True)
class FaultPlan:
    """The faults of one flight."""

    fault: tuple[Fault, ...] = param(default_factory=tuple)

    def at(self, where: str) -> tuple[Fault, ...]:
        """The faults applied by ``where`` (``proxy`` or ``emulator``)."""
        return tuple(f for f in self.fault if f.where == where)


def fault_plan(data: dict | list) -> FaultPlan:
    """A FaultPlan from ``{"fault": [{...}, ...]}`` or a plain list of fault tables."""
    if isinstance(data, list):
        data = {"fault": data}
    return build(FaultPlan, data)


def load_fault_plan(path) -> FaultPlan:
    """A FaultPlan from a TOML file of ``[[fault]]`` tables."""
    return fault_plan(load_toml(Path(path)))


# --- field level (the emulator) ------------------------------------------------------
class SampleFaults:
    """Field-level faults applied to the emulator's samples before they are encoded.

    :meth:`apply` takes the simulated time (s of motion), the device (``imu``, ``gnss``,
    ``rvs``) and its payload (an ImuSample; a GnssFix or None for a no-fix epoch; a
    (RadarAltitude, DopplerVelocity) pair) and returns the payload to send
    (:data:`SUPPRESSED`: nothing is sent) and the offset (s) to add to its time stamp. ``applied`` counts, per kind,
    the samples a fault changed or suppressed."""

    def __init__(self, faults, seed: int = 0) -> None:
        self.faults = tuple(f for f in faults if f.where == "emulator")
        self._rng = random.Random(seed)
        self._held: dict[str, object] = {}
        self.applied: dict[str, int] = {f.kind: 0 for f in self.faults}

    def apply(self, t_s: float, device: str, payload):
        stamp_s = 0.0
        for f in self.faults:
            if not f.active(t_s):
                self._held.pop(f.kind, None)
                continue
            if f.p < 1.0 and self._rng.random() >= f.p:
                continue
            out, dt = self._one(f, device, payload, t_s)
            if out is not payload or dt:
                self.applied[f.kind] += 1
            payload, stamp_s = out, stamp_s + dt
            if payload is SUPPRESSED:
                break
        return payload, stamp_s

    def _one(self, f: Fault, device: str, x, t_s: float):
        k = f.kind
        if k in ("timestamp_back", "timestamp_jump"):
            return x, -f.value if k == "timestamp_back" else f.value
        if device == "imu" and isinstance(x, ImuSample):
            if k == "imu_gap":
                return SUPPRESSED, 0.0
            if k == "imu_nan":
                return replace(x, dtheta_b_rad=(math.nan,) * 3), 0.0
            if k == "imu_out_of_range":
                return replace(x, dv_b_mps=(f.value * x.dt_s, 0.0, -9.8 * x.dt_s)), 0.0
        if device == "gnss" and isinstance(x, GnssFix) and x.valid:
            if k == "device_disconnect":
                return SUPPRESSED, 0.0
            if k == "gnss_nan":
                return replace(x, v_ned_mps=(math.nan, x.v_ned_mps[1], x.v_ned_mps[2]),
                               h_m=math.nan), 0.0
            if k == "gnss_out_of_range":
                return replace(x, h_m=f.value), 0.0
            if k == "gnss_step":
                return replace(x, lat_rad=x.lat_rad + f.value / EARTH_RADIUS_M), 0.0
            if k == "gnss_drag_off":
                d, rate = GnssThreat(kind="drag_off", start_s=f.start_s,
                                     rate_mps=f.value).offset(np.array([t_s]))
                v = x.v_ned_mps
                return replace(
                    x, lat_rad=x.lat_rad + d[0, 0] / EARTH_RADIUS_M,
                    lon_rad=x.lon_rad + d[0, 1] / (EARTH_RADIUS_M * math.cos(x.lat_rad)),
                    v_ned_mps=(v[0] + rate[0, 0], v[1] + rate[0, 1], v[2])), 0.0
            if k == "gnss_vel_frozen":
                held = self._held.setdefault(k, x.v_ned_mps)
                return replace(x, v_ned_mps=held), 0.0
        if device == "gnss" and x is None and k == "device_disconnect":
            return SUPPRESSED, 0.0
        if device == "rvs" and isinstance(x, tuple):
            alt, vel = x
            if k == "rvs_inf" and vel.valid:
                return (alt, replace(vel, vx_a_mps=math.inf)), 0.0
            if k == "rvs_stuck" and alt.valid and vel.valid:
                h, v = self._held.setdefault(k, (alt.height_m, (vel.vx_a_mps, vel.vz_a_mps)))
                return (replace(alt, height_m=h), replace(vel, vx_a_mps=v[0], vz_a_mps=v[1])), 0.0
        return x, 0.0


# --- byte level (the proxy) ----------------------------------------------------------
class _Side(asyncio.DatagramProtocol):
    def __init__(self, on_datagram: Callable[[bytes, tuple], None]):
        self._on = on_datagram

    def datagram_received(self, data: bytes, addr) -> None:
        self._on(data, addr)


class FaultProxy:
    """A loopback UDP proxy: the emulator sends to ``listen`` (``local_address`` once open),
    the proxy forwards to ``target`` (the daemon's flight-controller link) from its own
    socket, and forwards the daemon's answers back to the last sender. The plan's proxy
    faults apply to the emulator -> daemon direction; ``fc_link_loss`` to both.

    ``sim_time()`` gives the simulated time now (s of motion, None before the flight).
    ``stats`` counts forwarded, dropped, duplicated, delayed, corrupted and injected
    datagrams per direction and kind; ``bursts`` holds each burst's held span (simulated s
    at its first held datagram, at its release)."""

    def __init__(self, target: tuple[str, int], plan: FaultPlan | tuple, *,
                 sim_time: Callable[[], float | None], listen: tuple[str, int] = ("127.0.0.1", 0),
                 seed: int = 0) -> None:
        faults = plan.fault if isinstance(plan, FaultPlan) else tuple(plan)
        self.faults = tuple(f for f in faults if f.where == "proxy")
        self.target, self.listen = target, listen
        self._sim_time = sim_time
        self._rng = random.Random(seed)
        self._front = self._back = None
        self._peer: tuple | None = None
        self._held: list[bytes] = []
        self._burst_until: float | None = None
        self.bursts: list[tuple[float, float]] = []
        self._burst_from_s: float | None = None
        self._reorder_slot: bytes | None = None
        self.stats: dict[str, int] = {"up": 0, "down": 0, "up_forwarded": 0, "down_forwarded": 0}
        self.applied: dict[str, int] = {f.kind: 0 for f in self.faults}

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        self._front, _ = await loop.create_datagram_endpoint(lambda: _Side(self._from_emulator),
                                                             local_addr=self.listen)
        self._back, _ = await loop.create_datagram_endpoint(lambda: _Side(self._from_daemon),
                                                            local_addr=("127.0.0.1", 0))

    @property
    def local_address(self) -> tuple[str, int]:
        """Where the emulator is to send."""
        return self._front.get_extra_info("sockname")[:2]

    def close(self) -> None:
        for t in (self._front, self._back):
            if t is not None:
                t.close()

    def _active(self, kind: str) -> Fault | None:
        t = self._sim_time()
        for f in self.faults:
            if f.kind == kind and f.active(t):
                return f
        return None

    def _hit(self, f: Fault | None) -> bool:
        return f is not None and (f.p >= 1.0 or self._rng.random() < f.p)

    def _from_daemon(self, data: bytes, addr) -> None:
        self.stats["down"] += 1
        if self._active("fc_link_loss") is not None:
            self.applied["fc_link_loss"] += 1
            return
        if self._peer is not None:
            self._front.sendto(data, self._peer)
            self.stats["down_forwarded"] += 1

    def _from_emulator(self, data: bytes, addr) -> None:
        self._peer = addr
        self.stats["up"] += 1
        if self._hit(self._active("fc_link_loss")) or self._hit(self._active("drop")):
            self.applied["fc_link_loss" if self._active("fc_link_loss") else "drop"] += 1
            return
        f = self._active("crc")
        if self._hit(f) and len(data) > 12:
            self.applied["crc"] += 1
            b = bytearray(data)
            b[self._rng.randrange(10, len(b) - 2)] ^= 0x5A       # a payload byte: CRC now wrong
            data = bytes(b)
        f = self._active("garbage")
        if self._hit(f):
            self.applied["garbage"] += 1
            junk = bytes(self._rng.randrange(256) for _ in range(self._rng.randrange(8, 64)))
            self._forward(junk)                                  # a datagram of junk ...
            data = junk[:7] + data                               # ... and junk before a frame
        if self._hit(self._active("duplicate")):
            self.applied["duplicate"] += 1
            self._forward(data)
        if self._hit(self._active("reorder")):
            if self._reorder_slot is None:                      # hold this one behind the next
                self._reorder_slot = data
                self.applied["reorder"] += 1
                return
        f = self._active("jitter")
        if self._hit(f) and f.value > 0:
            self.applied["jitter"] += 1
            asyncio.get_running_loop().call_later(self._rng.uniform(0.0, f.value), self._forward, data)
            return
        f = self._active("burst")
        if f is not None and f.value > 0 or self._held:         # order kept past the window
            self._burst(data, f.value if f is not None else 0.0)
            return
        self._forward(data)

    def _burst(self, data: bytes, hold_s: float) -> None:
        """Hold datagrams for ``hold_s`` wall s, then release them all at once."""
        loop = asyncio.get_running_loop()
        self._held.append(data)
        self.applied["burst"] += 1
        if self._burst_until is None and hold_s > 0:
            self._burst_until = loop.time() + hold_s
            self._burst_from_s = self._sim_time()
            loop.call_later(hold_s, self._release)

    def _release(self) -> None:
        self.bursts.append((self._burst_from_s, self._sim_time()))
        held, self._held, self._burst_until = self._held, [], None
        for d in held:
            self._forward(d)

    def _forward(self, data: bytes) -> None:
        if self._back is None or self._back.is_closing():
            return
        self._back.sendto(data, self.target)
        self.stats["up_forwarded"] += 1
        slot, self._reorder_slot = self._reorder_slot, None
        if slot is not None:
            self._back.sendto(slot, self.target)
            self.stats["up_forwarded"] += 1
