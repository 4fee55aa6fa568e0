"""The device emulator: one simulated flight played over UDP the way the flight controller
and the three devices (strapdown IMU, GNSS receiver, RVS) would deliver it, in real time
or K times faster; acting as the flight controller it also answers the daemon (TIMESYNC,
stream requests) and scores the daemon's outputs against truth (``sim_link.scoring``).

Protocols (docs/emulator.md has the full contract):

- ``mavlink``: the emulated flight controller (system 1, component 1, a fixed-wing
  ArduPilot) binds ``bind_host:bind_port`` (127.0.0.1:14551) and sends to the target
  (``udpout:127.0.0.1:14550``): HEARTBEAT and SYSTEM_TIME at 1 Hz, HIGHRES_IMU at the IMU
  rate (mean rates over the interval, SI, FRD), GPS_INPUT at the GNSS rate, DISTANCE_SENSOR
  and OPTICAL_FLOW at the RVS rate. SET_MESSAGE_INTERVAL changes these rates (decimation
  of the device's own samples; never faster than the device) and is answered with
  COMMAND_ACK (DENIED for the messages in ``refuse_streams``); SET_GPS_GLOBAL_ORIGIN is
  echoed with GPS_GLOBAL_ORIGIN, MAV_CMD_DO_SET_HOME accepted. A simulated reboot
  (``reboot_at_s``, or :meth:`Emulator.reboot`): HEARTBEAT, SYSTEM_TIME and TIMESYNC stop
  and commands go unanswered for ``reboot_gap_s`` (FC seconds), the stream intervals return
  to their defaults, and SYSTEM_TIME's time_boot_ms starts again from 0; the sensor
  messages keep their time stamps, so that the flight stays scoreable.
- ``serial-frames``: the IMU as KNS IMU frames (increments), the RVS as KNS RVS frames and
  the GNSS receiver as UBX NAV-PVT, each to its own UDP port, each device with its own
  clock; the flight-controller link (HEARTBEAT, SYSTEM_TIME, TIMESYNC, the daemon's
  outputs) stays MAVLink.

Clocks. Every device clock advances ``speedup`` times faster than the injected monotonic
clock. The flight controller's clock reads ``clocks.fc_boot_s`` when the link opens; the
sample of simulated time t (s, from the start of play) is time-stamped
``fc_flight0_s + t`` (its time of validity) and sent when the flight controller's clock
reads that value. GPS time runs with the flight controller's clock from
``clocks.gps_start_utc``; the KNS IMU and RVS clocks are the flight controller's plus a
constant offset.

The flight begins with a stationary ground hold (the scenario's alignment window, when
its trajectory starts at rest) so that the daemon can level its INS; the scenario's
timeline (GNSS on, lost, outages) is shifted by it, and by default the receiver has a fix
during the hold (the vehicle at its launch point: the daemon's initial position), then
none from the start of motion until the scenario's GNSS-on. Pure: nothing happens at import; the
clock, the sleep function and the random seed are injected.
"""
from __future__ import annotations

import asyncio
import heapq
import itertools
import logging
import math
import time
from collections import deque
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.codecs.kns_frames import RvsFlags, pack_imu_frame, pack_rvs_frame
from drivers.codecs.ubx import encode_nav_pvt
from drivers.samples import AttitudeReference, DopplerVelocity, GnssFix, ImuSample, RadarAltitude
from drivers.transports import Transport, transport_for_url

from .faults import SUPPRESSED, SampleFaults
from .scenario import Outage, Scenario
from .scoring import Scorer, write_json, write_plot
from .sensors import AhrsErrorConfig
from .sensors.common import MG_MPS2
from .stream import SimulatedFlight
from .trajectory import Segment

log = logging.getLogger(__name__)

Clock = Callable[[], float]
Sleep = Callable[[float], Awaitable[None]]

PROTOCOLS = ("mavlink", "serial-frames")
GPS_EPOCH_UNIX_S = 315_964_800          # 1980-01-06T00:00:00Z in Unix seconds
GPS_MINUS_UTC_S = 18                    # leap seconds, GPS - UTC, since 2017-01-01
WEEK_S = 604_800
_IMU, _GNSS, _RVS, _ATT = 0, 1, 2, 3    # event kinds of the flight
_DEVICE = {_IMU: "imu", _GNSS: "gnss", _RVS: "rvs", _ATT: "ahrs"}
_HIGHRES_IMU_ACC_GYRO = 0x3F
PACE_STEP_S = 0.005                     # wall s per wait while pacing to the daemon
PACE_MAX_HOLD_S = 2.0                   # wall s held at most before pacing gives up (until an output)
_DISTANCE_MIN_CM = 20
_DISTANCE_MAX_CM = 65_000               # u16 cm: the radar height beyond 650 m is out of range
_U16_MAX = 0xFFFF


def gps_seconds_from_utc(utc_iso: str) -> float:
    """GPS seconds since the GPS epoch of a UTC time given as ISO 8601 (``...Z``)."""
    return datetime.fromisoformat(utc_iso).timestamp() - GPS_EPOCH_UNIX_S + GPS_MINUS_UTC_S


def ground_hold(scn: Scenario, hold_s: float, *, gnss_on_ground: bool = False) -> Scenario:
    """``scn`` with a stationary hold of ``hold_s`` s before its flight plan; every time of
    its timeline (GNSS on/lost, outages, faults, RVS outages) shifted by ``hold_s``. With
    ``gnss_on_ground`` the receiver also has a fix during the hold (the vehicle at its
    launch point): GNSS is then on from 0 with an outage from the start of motion to the
    scenario's GNSS-on."""
    if hold_s <= 0.0:
        return scn
    tl = scn.timeline

    def shift(t):
        return None if t is None else t + hold_s

    traj = replace(scn.trajectory, segment=(Segment("hold", duration_s=hold_s),) + scn.trajectory.segment,
                   duration_s=scn.trajectory.duration_s + hold_s)
    outages = tuple(replace(o, start_s=o.start_s + hold_s) for o in tl.gnss_outage)
    gnss_on_s = tl.gnss_on_s + hold_s
    if gnss_on_ground:
        if tl.gnss_on_s > 0.0:
            outages = (Outage(start_s=hold_s, duration_s=tl.gnss_on_s),) + outages
        gnss_on_s = 0.0
    timeline = replace(tl, gnss_on_s=gnss_on_s, gnss_lost_s=shift(tl.gnss_lost_s), rvs_on_s=shift(tl.rvs_on_s),
                       gnss_outage=outages,
                       gnss_fault=tuple(replace(f, start_s=f.start_s + hold_s) for f in tl.gnss_fault))
    rvs = replace(scn.rvs, outages=tuple((s + hold_s, d) for s, d in scn.rvs.outages))
    return replace(scn, trajectory=traj, timeline=timeline, rvs=rvs)


@dataclass(frozen=True)
class DeviceClocks:
    """The devices' clocks (all advance ``speedup`` times faster than the monotonic clock)."""

    fc_boot_s: float = 1000.0                   # flight-controller time since boot when the link opens, s
    gps_start_utc: str = "2024-06-01T08:00:00+00:00"   # UTC when the FC clock reads fc_boot_s
    imu_minus_fc_s: float = 5.0                 # KNS IMU clock minus FC clock, s (serial-frames)
    rvs_minus_fc_s: float = 12.0                # KNS RVS clock minus FC clock, s (serial-frames)


@dataclass(frozen=True)
class EmulatorConfig:
    """What to play, where, how fast. ``duration_s`` limits the simulated seconds played
    from the start of play (ground hold included); ``ground_hold_s`` None takes the
    scenario's alignment window when its trajectory starts at rest. ``wait_peer_s``: wall
    seconds to wait for the daemon's HEARTBEAT before the flight starts (0: start at once;
    ``require_peer``: fail instead of starting without it). ``linger_s``: wall seconds to
    keep listening after the last sample."""

    scenario: Scenario
    seed: int = 1
    protocol: str = "mavlink"
    speedup: float = 1.0
    target_url: str = "udpout:127.0.0.1:14550"
    bind_host: str = "127.0.0.1"
    bind_port: int = 14551
    imu_url: str = "udpout:127.0.0.1:14560"
    rvs_url: str = "udpout:127.0.0.1:14561"
    gnss_url: str = "udpout:127.0.0.1:14562"
    duration_s: float | None = None
    ground_hold_s: float | None = None
    gnss_on_ground: bool = True                 # the receiver has a fix during the ground hold
    wait_peer_s: float = 0.0
    require_peer: bool = False
    linger_s: float = 1.0
    system_id: int = 1
    component_id: int = 1
    clocks: DeviceClocks = DeviceClocks()
    gnss_no_fix_messages: bool = True           # the receiver reports "no fix" while GNSS is off
    status_period_s: float = 0.5                # wall s between status callbacks
    score_period_s: float = 0.25                # wall s between scoring batches
    max_tx_buffer_bytes: int = 1 << 20          # per socket; beyond it a packet is dropped (counted)
    rx_queue_size: int = 4096                   # received datagrams held; the oldest is dropped beyond
    batch_events: int = 512                     # samples generated per batch (one batch prefetched)
    refuse_streams: tuple[str, ...] = ()        # SET_MESSAGE_INTERVAL for these: DENIED
    reboot_at_s: float | None = None            # simulated s from the start of play: reboot once
    reboot_gap_s: float = 5.0                   # FC s of silence of a reboot
    faults: tuple = ()                          # sim_link.faults.Fault: field-level ones applied here
    # hold the flight while the daemon's newest ODOMETRY (time_base "fusion": stamped on the
    # flight controller's clock) is more than this many simulated s behind the samples
    # played: on a loaded machine a test's flight is slowed, every clock with it, instead
    # of starved; None: never
    pace_lag_s: float | None = None

    def __post_init__(self):
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {PROTOCOLS}, got {self.protocol!r}")
        if not self.speedup > 0.0:
            raise ValueError("speedup must be > 0")
        if self.duration_s is not None and self.duration_s <= 0.0:
            raise ValueError("duration_s must be > 0")


class PeerTimeout(RuntimeError):
    """The daemon's HEARTBEAT did not arrive within ``wait_peer_s``."""


# --- links --------------------------------------------------------------------------
class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self, link: BoundUdpLink):
        self._link = link

    def datagram_received(self, data: bytes, addr) -> None:
        self._link._deliver(data, addr)

    def error_received(self, exc: Exception) -> None:
        self._link.stats["errors"] += 1


class BoundUdpLink:
    """UDP bound to ``local`` that sends to ``remote`` and receives on the same socket (the
    flight controller's side of ``udpout:`` on the daemon). Sends beyond
    ``max_tx_buffer_bytes`` of kernel-refused backlog are dropped and counted; received
    datagrams wait in a queue of ``queue_size`` (the oldest dropped, counted)."""

    def __init__(self, local: tuple[str, int], remote: tuple[str, int], *, clock: Clock,
                 queue_size: int = 4096, max_tx_buffer_bytes: int = 1 << 20):
        self.local, self.remote = local, remote
        self._clock = clock
        self._rx: asyncio.Queue = asyncio.Queue(queue_size)
        self._max_tx = max_tx_buffer_bytes
        self._transport: asyncio.DatagramTransport | None = None
        self.stats = {"tx_packets": 0, "tx_bytes": 0, "tx_dropped": 0, "rx_packets": 0, "rx_dropped": 0,
                      "errors": 0}
        self.last_peer = None

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(lambda: _Datagrams(self), local_addr=self.local)

    @property
    def local_address(self) -> tuple:
        return self._transport.get_extra_info("sockname")

    def _deliver(self, data: bytes, addr) -> None:
        self.last_peer = addr
        self.stats["rx_packets"] += 1
        if self._rx.full():
            self._rx.get_nowait()
            self.stats["rx_dropped"] += 1
        self._rx.put_nowait((data, self._clock()))

    def send(self, data: bytes) -> bool:
        t = self._transport
        if t is None or t.is_closing() or t.get_write_buffer_size() > self._max_tx:
            self.stats["tx_dropped"] += 1
            return False
        t.sendto(data, self.remote)
        self.stats["tx_packets"] += 1
        self.stats["tx_bytes"] += len(data)
        return True

    async def recv(self) -> tuple[bytes, float]:
        return await self._rx.get()

    async def close(self) -> None:
        if self._transport is not None:
            self._transport.close()


class TransportLink:
    """Any ``drivers.transports`` URL (``udp:``, ``tcp:``, ``serial:``, ``udpout:``) as a link."""

    def __init__(self, transport: Transport):
        self.transport = transport
        self.stats = {"tx_packets": 0, "tx_dropped": 0}

    async def open(self) -> None:
        await self.transport.open()

    def send(self, data: bytes) -> bool:
        before = self.transport.stats.tx_dropped
        self.transport.send(data)
        ok = self.transport.stats.tx_dropped == before
        self.stats["tx_packets" if ok else "tx_dropped"] += 1
        return ok

    async def recv(self) -> tuple[bytes, float]:
        return await self.transport.recv()

    async def close(self) -> None:
        await self.transport.close()


def _host_port(url: str) -> tuple[str, int]:
    _, _, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    return host.strip("[]"), int(port)


# --- streams the flight controller sends --------------------------------------------
@dataclass
class Stream:
    """One message the flight controller can stream. ``native_hz``: the device rate its
    data come at (0 for clock-driven messages, which go at any interval); ``interval_s``:
    the current interval in device seconds, None when disabled."""

    name: str
    msg_id: int
    native_hz: float
    default_interval_s: float | None
    interval_s: float | None = None
    count: int = 0                 # device samples seen since the last message (decimation)

    def __post_init__(self):
        self.interval_s = self.default_interval_s

    def decimation(self) -> int:
        """Device samples per message at the current interval (at least 1)."""
        if self.interval_s is None or self.native_hz <= 0.0:
            return 1
        return max(1, round(self.interval_s * self.native_hz))

    def achieved_hz(self) -> float | None:
        """The rate (device-time Hz) the stream goes at now, None when disabled."""
        if self.interval_s is None:
            return None
        if self.native_hz <= 0.0:
            return 1.0 / self.interval_s
        return self.native_hz / self.decimation()


@dataclass
class _SendStat:
    count: int = 0
    first_wall_s: float = math.nan
    last_wall_s: float = math.nan
    first_dev_s: float = math.nan
    last_dev_s: float = math.nan

    def add(self, wall_s: float, dev_s: float) -> None:
        if not self.count:
            self.first_wall_s, self.first_dev_s = wall_s, dev_s
        self.count += 1
        self.last_wall_s, self.last_dev_s = wall_s, dev_s

    def as_dict(self) -> dict:
        def rate(a, b):
            return (self.count - 1) / (b - a) if self.count > 1 and b > a else None
        return {"count": self.count, "rate_device_hz": rate(self.first_dev_s, self.last_dev_s),
                "rate_wall_hz": rate(self.first_wall_s, self.last_wall_s)}


@dataclass
class _ImuSum:
    dtheta_b_rad: np.ndarray = field(default_factory=lambda: np.zeros(3))
    dv_b_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    dt_s: float = 0.0

    def add(self, s: ImuSample) -> None:
        self.dtheta_b_rad += s.dtheta_b_rad
        self.dv_b_mps += s.dv_b_mps
        self.dt_s += s.dt_s

    def take(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean angular rate (rad/s) and specific force (m/s^2) over the summed interval."""
        out = self.dtheta_b_rad / self.dt_s, self.dv_b_mps / self.dt_s
        self.dtheta_b_rad, self.dv_b_mps, self.dt_s = np.zeros(3), np.zeros(3), 0.0
        return out


@dataclass
class EmulatorStatus:
    """What the emulator is doing now (for a live status line)."""

    phase: str                              # "waiting", "flying", "lingering", "done"
    t_s: float | None                       # simulated time played, s from the start of play
    t_motion_s: float | None                # from the start of motion
    t_end_s: float
    motion_start_s: float                   # the ground hold, s
    speedup: float
    mode: str                               # the daemon's mode (STATUSTEXT)
    live: dict                              # latest scored errors per output source
    sent_hz: dict[str, float]               # device-time rates of the devices over the last window
    received_hz: dict[str, float]           # wall rates of the daemon's outputs over the last window
    late_max_s: float                       # worst lateness of a send in the last window, wall s
    peer: bool


class Emulator:
    """Plays ``cfg`` (see the module docstring). ``clock`` is the monotonic clock (s) and
    ``sleep`` the matching asyncio sleep; ``on_status`` gets an :class:`EmulatorStatus`
    every ``cfg.status_period_s`` wall seconds. ``run()`` returns the report (a dict)."""

    def __init__(self, cfg: EmulatorConfig, *, clock: Clock = time.monotonic, sleep: Sleep = asyncio.sleep,
                 on_status: Callable[[EmulatorStatus], None] | None = None):
        self.cfg = cfg
        self._clock, self._sleep, self._on_status = clock, sleep, on_status
        scn = cfg.scenario
        hold = cfg.ground_hold_s
        if hold is None:
            hold = scn.initial.alignment_s if scn.trajectory.speed_mps == 0.0 else 0.0
        self.hold_s = float(hold)
        self.scenario = ground_hold(scn, self.hold_s, gnss_on_ground=cfg.gnss_on_ground)
        # the flight controller's own attitude estimate (ATTITUDE), mavlink protocol only
        self.flight = SimulatedFlight(self.scenario, seed=cfg.seed,
                                      ahrs=AhrsErrorConfig() if cfg.protocol == "mavlink" else None)
        self.traj = self.flight.traj
        self.t_end_s = float(self.traj.duration_s if cfg.duration_s is None
                             else min(cfg.duration_s, self.traj.duration_s))
        devices = {"imu": cfg.clocks.imu_minus_fc_s} if cfg.protocol == "serial-frames" else {}
        self.scorer = Scorer(self.traj, speedup=cfg.speedup, motion_start_s=self.hold_s, device_clocks_s=devices)
        self._mav = mavlink.MAVLink(None, srcSystem=cfg.system_id, srcComponent=cfg.component_id)
        self._rx_mav = mavlink.MAVLink(None)
        self._rx_mav.robust_parsing = True
        self.streams = self._make_streams()
        self._streams_by_name = {st.name: st for st in self.streams.values()}
        self._imu_sums = {name: _ImuSum() for name in ("HIGHRES_IMU", "SCALED_IMU")}
        self._pending_rvs: RadarAltitude | None = None
        self._kns_counter = {"imu": 0, "rvs": 0}
        self.sent: dict[str, _SendStat] = {}
        self.requests: deque[dict] = deque(maxlen=1000)       # the latest stream requests
        self.commands: deque[dict] = deque(maxlen=1000)       # the latest other commands
        self.commands_total = 0
        self.timesync = {"requests_answered": 0, "replies_received": 0, "rtt_max_s": None}
        self._ts_sent: dict[int, float] = {}
        self.late = {"n": 0, "late_5ms": 0, "late_50ms": 0, "max_s": 0.0, "sum_s": 0.0}
        self._late_window_max = 0.0
        self.rx_stats = {"packets": 0, "messages": 0, "bad_data": 0, "from_peer": {}}
        self.phase = "idle"
        self._peer_seen = asyncio.Event()
        self._stop = asyncio.Event()
        self._fc_flight0_s: float | None = None
        self._mono_open: float | None = None
        self._mono_flight0: float | None = None
        self._peer_t_s: float | None = None      # simulated s of the daemon's newest ODOMETRY
        self.paced_s = 0.0                       # wall s the flight was held (pace_lag_s)
        self._pace_given_up = False
        self._t_played_s: float | None = None
        self._device_counts = {"imu": 0, "gnss": 0, "rvs": 0}
        self._window = None
        self._event_iter: Iterator | None = None
        self._gps0_s = gps_seconds_from_utc(cfg.clocks.gps_start_utc)
        self.fc_link = None
        self.origin_e7: tuple[int, int, int] | None = None    # the FC's origin, once set
        self.device_links: dict = {}
        self.wall_s: float | None = None
        self.cpu_s: float | None = None
        self.reboots: list[dict] = []
        self._rebooting_until_fc = -math.inf
        self._boot_fc_s = 0.0                    # FC clock at the latest (simulated) boot
        self.faults = SampleFaults(cfg.faults, seed=cfg.seed) if cfg.faults else None

    # --- streams ------------------------------------------------------------------
    def _make_streams(self) -> dict[int, Stream]:
        scn, mav_sensors = self.scenario, self.cfg.protocol == "mavlink"
        imu_hz, gnss_hz, rvs_hz = self.flight.rate_hz, scn.gnss.rate_hz, scn.rvs.rate_hz

        def on(hz):
            return 1.0 / hz if mav_sensors else None

        streams = [
            Stream("HEARTBEAT", mavlink.MAVLINK_MSG_ID_HEARTBEAT, 0.0, 1.0),
            Stream("SYSTEM_TIME", mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, 0.0, 1.0),
            Stream("TIMESYNC", mavlink.MAVLINK_MSG_ID_TIMESYNC, 0.0, None),
        ]
        if mav_sensors:
            streams += [
                Stream("HIGHRES_IMU", mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, imu_hz, on(imu_hz)),
                Stream("SCALED_IMU", mavlink.MAVLINK_MSG_ID_SCALED_IMU, imu_hz, None),
                Stream("GPS_INPUT", mavlink.MAVLINK_MSG_ID_GPS_INPUT, gnss_hz, on(gnss_hz)),
                Stream("GPS_RAW_INT", mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, gnss_hz, None),
                Stream("DISTANCE_SENSOR", mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR, rvs_hz, on(rvs_hz)),
                Stream("OPTICAL_FLOW", mavlink.MAVLINK_MSG_ID_OPTICAL_FLOW, rvs_hz, on(rvs_hz)),
                Stream("ATTITUDE", mavlink.MAVLINK_MSG_ID_ATTITUDE, self.flight.ahrs.rate_hz,
                       on(self.flight.ahrs.rate_hz)),
            ]
        return {s.msg_id: s for s in streams}

    def _stream(self, name: str) -> Stream | None:
        return self._streams_by_name.get(name)

    # --- clocks -------------------------------------------------------------------
    def fc_now_s(self) -> float:
        """The flight controller's clock now, s."""
        return self.cfg.clocks.fc_boot_s + self.cfg.speedup * (self._clock() - self._mono_open)

    def _mono_of_fc(self, fc_s: float) -> float:
        return self._mono_open + (fc_s - self.cfg.clocks.fc_boot_s) / self.cfg.speedup

    def gps_seconds(self, fc_s: float) -> float:
        """GPS time (s since the GPS epoch) at flight-controller time ``fc_s``."""
        return self._gps0_s + (fc_s - self.cfg.clocks.fc_boot_s)

    # --- sending ------------------------------------------------------------------
    def _send(self, name: str, data: bytes, dev_s: float, link=None) -> None:
        if (link or self.fc_link).send(data):
            self.sent.setdefault(name, _SendStat()).add(self._clock(), dev_s)

    def _pack(self, msg) -> bytes:
        data = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        return data

    def _heartbeat(self) -> bytes:
        flying = self.phase in ("flying", "lingering")
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if flying else 0)
        return self._pack(self._mav.heartbeat_encode(
            mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, base,
            10 if flying else 0,                               # ArduPlane AUTO / MANUAL
            mavlink.MAV_STATE_ACTIVE if flying else mavlink.MAV_STATE_STANDBY))

    def _system_time(self, fc_s: float) -> bytes:
        unix_s = GPS_EPOCH_UNIX_S + self.gps_seconds(fc_s) - GPS_MINUS_UTC_S
        return self._pack(self._mav.system_time_encode(round(unix_s * 1e6),
                                                       round((fc_s - self._boot_fc_s) * 1e3)))

    def rebooting(self, fc_s: float | None = None) -> bool:
        """Whether the flight controller is (simulated) rebooting at FC time ``fc_s``."""
        return (self.fc_now_s() if fc_s is None else fc_s) < self._rebooting_until_fc

    def reboot(self) -> None:
        """Simulate a reboot now (see the module docstring)."""
        fc = self.fc_now_s()
        self._rebooting_until_fc = fc + self.cfg.reboot_gap_s
        self._boot_fc_s = fc + self.cfg.reboot_gap_s
        for st in self.streams.values():
            st.interval_s, st.count = st.default_interval_s, 0
        t_s = None if self._fc_flight0_s is None else fc - self._fc_flight0_s
        self.reboots.append({"t_s": t_s, "gap_s": self.cfg.reboot_gap_s})
        log.info("emulator: flight controller reboot at t=%s s (%.1f s of silence)",
                 "-" if t_s is None else f"{t_s:.1f}", self.cfg.reboot_gap_s)

    def motion_time_s(self) -> float | None:
        """Simulated time now, s from the start of motion (None before the flight)."""
        if self._mono_flight0 is None:
            return None
        return (self._clock() - self._mono_flight0) * self.cfg.speedup - self.hold_s

    def _emit(self, t_s: float, kind: int, payload) -> None:
        fc_s = self._fc_flight0_s + t_s
        if self.faults is not None:                     # field-level faults (sim_link.faults)
            payload, stamp_s = self.faults.apply(t_s - self.hold_s, _DEVICE[kind], payload)
            if payload is SUPPRESSED:
                return
            fc_s += stamp_s
        if kind == _IMU:
            self._device_counts["imu"] += 1
            if self.cfg.protocol == "mavlink":
                self._emit_imu(payload, fc_s)
            else:
                c = self._kns_counter["imu"]
                self._kns_counter["imu"] = (c + 1) & 0xFFFF
                dev_s = fc_s + self.cfg.clocks.imu_minus_fc_s
                frame = pack_imu_frame(counter=c, t_device_us=round(dev_s * 1e6), dtheta_b_rad=payload.dtheta_b_rad,
                                       dv_b_mps=payload.dv_b_mps, interval_us=round(payload.dt_s * 1e6))
                self._send("KNS_IMU", frame, dev_s, self.device_links["imu"])
        elif kind == _GNSS:
            self._device_counts["gnss"] += 1
            self._emit_gnss(payload, fc_s)
        elif kind == _ATT:
            if self._due(self._stream("ATTITUDE")):
                msg = self._mav.attitude_encode(round(fc_s * 1e3) & 0xFFFFFFFF, payload.roll_rad,
                                                payload.pitch_rad, payload.yaw_rad, 0.0, 0.0, 0.0)
                self._send("ATTITUDE", self._pack(msg), fc_s)
        else:
            self._device_counts["rvs"] += 1
            alt, vel = payload
            if self.cfg.protocol == "mavlink":
                self._emit_rvs(alt, vel, fc_s)
            else:
                c = self._kns_counter["rvs"]
                self._kns_counter["rvs"] = (c + 1) & 0xFFFF
                dev_s = fc_s + self.cfg.clocks.rvs_minus_fc_s
                flags = (RvsFlags.HEIGHT_VALID if alt.valid else 0) | (RvsFlags.VELOCITY_VALID if vel.valid else 0)
                frame = pack_rvs_frame(counter=c, t_device_us=round(dev_s * 1e6), height_m=alt.height_m,
                                       vx_a_mps=vel.vx_a_mps, vz_a_mps=vel.vz_a_mps, flags=int(flags),
                                       quality=vel.quality if vel.valid else 0)
                self._send("KNS_RVS", frame, dev_s, self.device_links["rvs"])

    def _due(self, stream: Stream | None) -> bool:
        """Count one device sample on ``stream``; whether a message is due now."""
        if stream is None or stream.interval_s is None:
            return False
        stream.count += 1
        if stream.count >= stream.decimation():
            stream.count = 0
            return True
        return False

    def _emit_imu(self, s: ImuSample, fc_s: float) -> None:
        for name in ("HIGHRES_IMU", "SCALED_IMU"):
            st = self._stream(name)
            if st is None or st.interval_s is None:
                continue
            acc = self._imu_sums[name]
            acc.add(s)
            if not self._due(st):
                continue
            w, f = acc.take()
            if name == "HIGHRES_IMU":
                msg = self._mav.highres_imu_encode(round(fc_s * 1e6), *f, *w, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 25.0,
                                                   _HIGHRES_IMU_ACC_GYRO if s.valid else 0)
            else:
                mg = np.clip(np.round(f / MG_MPS2), -32767, 32767).astype(int)
                mrad = np.clip(np.round(w * 1e3), -32767, 32767).astype(int)
                msg = self._mav.scaled_imu_encode(round(fc_s * 1e3), *map(int, mg), *map(int, mrad), 0, 0, 0, 2500)
            self._send(name, self._pack(msg), fc_s)

    def _emit_gnss(self, fix: GnssFix | None, fc_s: float) -> None:
        """One receiver epoch at flight-controller time ``fc_s`` (``fix`` None: no fix)."""
        gps_s = self.gps_seconds(fc_s)
        week = int(gps_s // WEEK_S)
        tow_s = gps_s - week * WEEK_S
        if self.cfg.protocol == "serial-frames":
            if fix is None:
                fix = GnssFix(t_device_s=tow_s, t_rx_s=0.0, source="sim/gnss", valid=False, lat_rad=0.0,
                              lon_rad=0.0, h_m=None, fix_type=1, num_sats=2, ready=False)
            utc = datetime.fromtimestamp(GPS_EPOCH_UNIX_S + gps_s - GPS_MINUS_UTC_S, tz=timezone.utc)
            frame = encode_nav_pvt(replace(fix, t_valid_s=tow_s), year=utc.year, month=utc.month, day=utc.day)
            self._send("NAV-PVT", frame, gps_s, self.device_links["gnss"])
            return
        valid = fix is not None and fix.valid
        for name in ("GPS_INPUT", "GPS_RAW_INT"):
            if not self._due(self._stream(name)):
                continue
            if name == "GPS_INPUT":
                msg = self._gps_input(fix if valid else None, fc_s, week, tow_s)
            else:
                msg = self._gps_raw_int(fix if valid else None, fc_s)
            self._send(name, self._pack(msg), fc_s)

    def _gps_input(self, fix: GnssFix | None, fc_s: float, week: int, tow_s: float):
        G = mavlink
        dop = G.GPS_INPUT_IGNORE_FLAG_HDOP | G.GPS_INPUT_IGNORE_FLAG_VDOP
        if fix is None:
            ignore = (dop | G.GPS_INPUT_IGNORE_FLAG_ALT | G.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ
                      | G.GPS_INPUT_IGNORE_FLAG_VEL_VERT | G.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY
                      | G.GPS_INPUT_IGNORE_FLAG_HORIZONTAL_ACCURACY | G.GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY)
            return self._mav.gps_input_encode(round(fc_s * 1e6), 0, ignore, round(tow_s * 1e3), week,
                                              G.GPS_FIX_TYPE_NO_FIX, 0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                              0.0, 0.0, 0.0, 2)
        vn, ve, vd = fix.v_ned_mps
        return self._mav.gps_input_encode(
            round(fc_s * 1e6), 0, dop, round(tow_s * 1e3), week, G.GPS_FIX_TYPE_3D_FIX,
            round(math.degrees(fix.lat_rad) * 1e7), round(math.degrees(fix.lon_rad) * 1e7),
            fix.h_m, 0.0, 0.0, vn, ve, vd, fix.sigma_vel_mps or 0.0, fix.sigma_h_m or 0.0, fix.sigma_v_m or 0.0,
            fix.num_sats if fix.num_sats is not None else 255)

    def _gps_raw_int(self, fix: GnssFix | None, fc_s: float):
        if fix is None:
            return self._mav.gps_raw_int_encode(round(fc_s * 1e6), mavlink.GPS_FIX_TYPE_NO_FIX, 0, 0, 0,
                                                _U16_MAX, _U16_MAX, _U16_MAX, _U16_MAX, 2)
        vn, ve, _ = fix.v_ned_mps
        cog = round(math.degrees(math.atan2(ve, vn)) % 360.0 * 100.0) % 36000
        alt_mm = round(fix.h_m * 1e3)
        return self._mav.gps_raw_int_encode(
            round(fc_s * 1e6), mavlink.GPS_FIX_TYPE_3D_FIX, round(math.degrees(fix.lat_rad) * 1e7),
            round(math.degrees(fix.lon_rad) * 1e7), alt_mm, _U16_MAX, _U16_MAX,
            min(round(math.hypot(vn, ve) * 100.0), _U16_MAX - 1), cog, fix.num_sats,
            alt_ellipsoid=alt_mm, h_acc=round(fix.sigma_h_m * 1e3), v_acc=round(fix.sigma_v_m * 1e3),
            vel_acc=round(fix.sigma_vel_mps * 1e3))

    def _emit_rvs(self, alt: RadarAltitude, vel: DopplerVelocity, fc_s: float) -> None:
        if self._due(self._stream("DISTANCE_SENSOR")):
            cm = min(max(round(alt.height_m * 100.0), 0), _U16_MAX)
            msg = self._mav.distance_sensor_encode(
                round(fc_s * 1e3), _DISTANCE_MIN_CM, _DISTANCE_MAX_CM, cm, mavlink.MAV_DISTANCE_SENSOR_RADAR, 0,
                mavlink.MAV_SENSOR_ROTATION_PITCH_270, 255, signal_quality=100 if alt.valid else 1)
            self._send("DISTANCE_SENSOR", self._pack(msg), fc_s)
        if self._due(self._stream("OPTICAL_FLOW")):
            ok = vel.valid
            msg = self._mav.optical_flow_encode(
                round(fc_s * 1e6), 0, 0, 0, vel.vx_a_mps if ok else 0.0, vel.vz_a_mps if ok else 0.0,
                min(vel.quality, 255) if ok else 0, alt.height_m if alt.valid else -1.0)
            self._send("OPTICAL_FLOW", self._pack(msg), fc_s)

    # --- the flight ---------------------------------------------------------------
    def _events(self) -> Iterator[tuple[float, int, object]]:
        """(t_s, kind, payload) of the flight in time order up to ``t_end_s``: IMU samples,
        GNSS epochs (a GnssFix, or None for a no-fix epoch) and RVS (height, velocity) pairs."""
        sim, t_end = self.flight, self.t_end_s
        streams = [sim.samples()]
        if self.cfg.gnss_no_fix_messages:
            rate = self.scenario.gnss.rate_hz
            epochs = np.arange(1, int(self.traj.duration_s * rate) + 1) / rate
            streams.append((float(t), None) for t in epochs if not sim.gnss_available(t))
        for t_s, s in heapq.merge(*streams, key=lambda ts: ts[0]):
            t_s = float(t_s)
            if t_s > t_end + 1e-9:
                return
            if s is None or isinstance(s, GnssFix):
                yield t_s, _GNSS, s
            elif isinstance(s, ImuSample):
                yield t_s, _IMU, s
            elif isinstance(s, RadarAltitude):
                self._pending_rvs = s
            elif isinstance(s, DopplerVelocity):
                yield t_s, _RVS, (self._pending_rvs, s)
            elif isinstance(s, AttitudeReference):
                yield t_s, _ATT, s

    async def _play(self, first: asyncio.Future) -> None:
        """Send the flight's samples, each when the flight controller's clock reaches its
        time stamp; generation runs one batch ahead in a worker thread (``first`` is the
        first batch, started before the flight clock)."""
        loop = asyncio.get_running_loop()
        nxt = first
        k = 0
        try:
            while not self._stop.is_set():
                batch = await nxt
                if not batch:
                    break
                nxt = loop.run_in_executor(None, self._take_batch)
                for t_s, kind, payload in batch:
                    if self._stop.is_set():
                        break
                    await self._pace(t_s)
                    due = self._mono_flight0 + t_s / self.cfg.speedup
                    now = self._clock()
                    if due > now:
                        await self._sleep(due - now)
                    else:
                        self._count_late(now - due)
                        k += 1
                        if k % 64 == 0:
                            await self._sleep(0)
                    self._emit(t_s, kind, payload)
                    self._t_played_s = t_s
        finally:
            await nxt

    async def _pace(self, t_s: float) -> None:
        """Wait while the daemon's outputs lag more than ``pace_lag_s`` behind ``t_s``
        (simulated s); every clock of the flight stops meanwhile. At most PACE_MAX_HOLD_S at
        a time: outputs that do not come (a link fault, a quiet daemon) do not stop the
        flight -- pacing resumes with the next output."""
        lag_max = self.cfg.pace_lag_s
        held_here = 0.0
        while (lag_max is not None and self._peer_t_s is not None and not self._pace_given_up
               and t_s - self._peer_t_s > lag_max and not self._stop.is_set()):
            if held_here > PACE_MAX_HOLD_S:
                self._pace_given_up = True
                return
            t0 = self._clock()
            await self._sleep(PACE_STEP_S)
            held = self._clock() - t0
            held_here += held
            self._mono_open += held
            self._mono_flight0 += held
            self.paced_s += held

    def _take_batch(self) -> list:
        """The next ``batch_events`` events of the flight (empty at its end); worker thread."""
        if self._event_iter is None:
            self._event_iter = self._events()
        return list(itertools.islice(self._event_iter, self.cfg.batch_events))

    def _count_late(self, late_s: float) -> None:
        lt = self.late
        lt["n"] += 1
        lt["sum_s"] += late_s
        lt["max_s"] = max(lt["max_s"], late_s)
        lt["late_5ms"] += late_s > 0.005
        lt["late_50ms"] += late_s > 0.05
        self._late_window_max = max(self._late_window_max, late_s)

    async def _housekeeping(self) -> None:
        """HEARTBEAT, SYSTEM_TIME and (when requested) TIMESYNC requests at their
        intervals of the flight controller's clock, from the moment the link opens."""
        clocked = [s for s in self.streams.values() if s.native_hz == 0.0]
        next_fc = {s.name: self.fc_now_s() for s in clocked}
        while True:
            fc = self.fc_now_s()
            at = self.cfg.reboot_at_s
            if (at is not None and not self.reboots and self._fc_flight0_s is not None
                    and fc >= self._fc_flight0_s + at):
                self.reboot()
            for s in clocked:
                if s.interval_s is None or self.rebooting(fc):
                    next_fc[s.name] = fc
                    continue
                if fc >= next_fc[s.name] - 1e-9:
                    self._send_clocked(s.name, fc)
                    # keep the schedule through a late wake; after a stall of more than an
                    # interval, start it again from now (no burst of stale messages)
                    nxt = next_fc[s.name] + s.interval_s
                    next_fc[s.name] = nxt if nxt > fc else fc + s.interval_s
            wake = min([next_fc[s.name] for s in clocked if s.interval_s is not None], default=fc + 1.0)
            # wake at the next send, and at least every 50 ms to see changed intervals
            await self._sleep(min(max((wake - self.fc_now_s()) / self.cfg.speedup, 0.0), 0.05))

    def _send_clocked(self, name: str, fc_s: float) -> None:
        if name == "HEARTBEAT":
            self._send(name, self._heartbeat(), fc_s)
        elif name == "SYSTEM_TIME":
            self._send(name, self._system_time(fc_s), fc_s)
        elif name == "TIMESYNC":
            ns = round(fc_s * 1e9)
            self._ts_sent[ns] = fc_s
            if len(self._ts_sent) > 64:
                self._ts_sent.pop(next(iter(self._ts_sent)))
            self._send(name, self._pack(self._mav.timesync_encode(0, ns)), fc_s)

    # --- receiving ----------------------------------------------------------------
    async def _receive(self) -> None:
        while True:
            data, t_rx = await self.fc_link.recv()
            self.rx_stats["packets"] += 1
            fc_rx = self.cfg.clocks.fc_boot_s + self.cfg.speedup * (t_rx - self._mono_open)
            try:
                msgs = self._rx_mav.parse_buffer(data) or []
            except mavlink.MAVError:
                self.rx_stats["bad_data"] += 1
                continue
            for msg in msgs:
                if msg.get_type() == "BAD_DATA":
                    self.rx_stats["bad_data"] += 1
                    continue
                self.rx_stats["messages"] += 1
                try:
                    self._handle(msg, fc_rx)
                except Exception:                       # a malformed message must not end the flight
                    self.rx_stats["handler_errors"] = self.rx_stats.get("handler_errors", 0) + 1
                    log.exception("emulator: cannot handle %s", msg.get_type())

    def _handle(self, msg, fc_rx_s: float) -> None:
        name = msg.get_type()
        if name == "ODOMETRY" and self._fc_flight0_s is not None:
            t = msg.time_usec * 1e-6 - self._fc_flight0_s
            self._peer_t_s = t if self._peer_t_s is None else max(self._peer_t_s, t)
            self._pace_given_up = False
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        key = f"{src[0]}/{src[1]}"
        self.rx_stats["from_peer"][key] = self.rx_stats["from_peer"].get(key, 0) + 1
        if name == "HEARTBEAT" and src != (self.cfg.system_id, self.cfg.component_id):
            self._peer_seen.set()
        if self.rebooting(fc_rx_s) and name != "HEARTBEAT":
            self.rx_stats["while_rebooting"] = self.rx_stats.get("while_rebooting", 0) + 1
        elif name == "TIMESYNC":
            self._timesync(msg, fc_rx_s)
        elif name in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(msg, src, fc_rx_s)
        elif name == "SET_GPS_GLOBAL_ORIGIN":
            self.commands.append({"t_s": self.scorer.sim_time(fc_rx_s), "message": name, "lat_e7": msg.latitude,
                                  "lon_e7": msg.longitude, "alt_mm": msg.altitude})
            self.origin_e7 = (msg.latitude, msg.longitude, msg.altitude)
            self._send_origin(fc_rx_s)
        self.scorer.feed(msg, fc_rx_s)

    def _timesync(self, msg, fc_rx_s: float) -> None:
        if msg.tc1 == 0:                    # a request: answer with our clock, echo theirs
            self._send("TIMESYNC", self._pack(self._mav.timesync_encode(round(self.fc_now_s() * 1e9), msg.ts1)),
                       fc_rx_s)
            self.timesync["requests_answered"] += 1
            self.scorer.timesync_pair(msg.ts1 * 1e-9, fc_rx_s)
        elif msg.ts1 in self._ts_sent:      # the answer to one of ours
            fc_tx = self._ts_sent.pop(msg.ts1)
            self.timesync["replies_received"] += 1
            rtt = fc_rx_s - fc_tx
            self.timesync["rtt_max_s"] = max(rtt, self.timesync["rtt_max_s"] or 0.0)
            self.scorer.timesync_pair(msg.tc1 * 1e-9, 0.5 * (fc_tx + fc_rx_s))

    def _command(self, msg, src: tuple[int, int], fc_rx_s: float) -> None:
        if msg.target_system not in (0, self.cfg.system_id) or msg.target_component not in (0, self.cfg.component_id):
            return
        G = mavlink
        cmd = msg.command
        entry = {"t_s": self.scorer.sim_time(fc_rx_s), "fc_s": fc_rx_s, "command": cmd,
                 "name": G.enums["MAV_CMD"][cmd].name if cmd in G.enums["MAV_CMD"] else str(cmd),
                 "from": f"{src[0]}/{src[1]}", "params": [msg.param1, msg.param2, msg.param3, msg.param4]}
        if cmd == G.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(int(msg.param1), msg.param2, fc_rx_s, entry["from"])
        elif cmd == G.MAV_CMD_GET_MESSAGE_INTERVAL:
            st = self.streams.get(int(msg.param1))
            interval_us = 0 if st is None else (-1 if st.interval_s is None else round(1e6 / st.achieved_hz()))
            self._send("MESSAGE_INTERVAL", self._pack(self._mav.message_interval_encode(int(msg.param1), interval_us)),
                       fc_rx_s)
            result = G.MAV_RESULT_ACCEPTED
        elif cmd in (G.MAV_CMD_REQUEST_MESSAGE, G.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            want = G.MAVLINK_MSG_ID_AUTOPILOT_VERSION if cmd != G.MAV_CMD_REQUEST_MESSAGE else int(msg.param1)
            result = self._send_requested(want, fc_rx_s)
        elif cmd == G.MAV_CMD_DO_SET_HOME:
            result = G.MAV_RESULT_ACCEPTED
        else:
            result = G.MAV_RESULT_UNSUPPORTED
        entry["result"] = G.enums["MAV_RESULT"][result].name
        self.commands.append(entry)
        self.commands_total += 1
        ack = self._mav.command_ack_encode(cmd, result, 0, 0, src[0], src[1])
        self._send("COMMAND_ACK", self._pack(ack), fc_rx_s)

    def _set_interval(self, msg_id: int, interval_us: float, fc_rx_s: float, sender: str) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL: -1 disables, 0 restores the default, > 0 is the
        interval in device microseconds (rounded to a whole number of device samples, never
        faster than the device). Unknown messages: UNSUPPORTED; other values: DENIED."""
        G = mavlink
        st = self.streams.get(msg_id)
        name = G.mavlink_map[msg_id].msgname if msg_id in G.mavlink_map else str(msg_id)
        if st is None:
            result = G.MAV_RESULT_UNSUPPORTED
        elif name in self.cfg.refuse_streams:
            result = G.MAV_RESULT_DENIED
        elif interval_us == -1:
            st.interval_s, result = None, G.MAV_RESULT_ACCEPTED
        elif interval_us == 0:
            st.interval_s, result = st.default_interval_s, G.MAV_RESULT_ACCEPTED
        elif interval_us > 0 and math.isfinite(interval_us):
            st.interval_s, result = max(interval_us * 1e-6, 1e-3), G.MAV_RESULT_ACCEPTED
        else:
            result = G.MAV_RESULT_DENIED
        self.requests.append({
            "t_s": self.scorer.sim_time(fc_rx_s), "from": sender, "message_id": msg_id, "message": name,
            "interval_us": interval_us,
            "requested_hz": 1e6 / interval_us if interval_us > 0 else None,
            "result": G.enums["MAV_RESULT"][result].name,
            "achieved_hz": None if st is None else st.achieved_hz()})
        return result

    def _send_origin(self, fc_s: float) -> None:
        lat, lon, alt = self.origin_e7
        self._send("GPS_GLOBAL_ORIGIN", self._pack(self._mav.gps_global_origin_encode(
            lat, lon, alt, round(fc_s * 1e6))), fc_s)

    def _send_requested(self, msg_id: int, fc_s: float) -> int:
        G = mavlink
        if msg_id == G.MAVLINK_MSG_ID_HEARTBEAT:
            self._send("HEARTBEAT", self._heartbeat(), fc_s)
        elif msg_id == G.MAVLINK_MSG_ID_SYSTEM_TIME:
            self._send("SYSTEM_TIME", self._system_time(fc_s), fc_s)
        elif msg_id == G.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
            if self.origin_e7 is None:
                return G.MAV_RESULT_FAILED                 # no origin yet (as ArduPilot)
            self._send_origin(fc_s)
        elif msg_id == G.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = G.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | G.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            msg = self._mav.autopilot_version_encode(caps, 0x04050000, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0)
            self._send("AUTOPILOT_VERSION", self._pack(msg), fc_s)
        else:
            return G.MAV_RESULT_UNSUPPORTED
        return G.MAV_RESULT_ACCEPTED

    # --- background ---------------------------------------------------------------
    async def _score_loop(self) -> None:
        while True:
            await asyncio.sleep(self.cfg.score_period_s)
            self.scorer.flush()

    async def _status_loop(self) -> None:
        while True:
            await asyncio.sleep(self.cfg.status_period_s)
            if self._on_status is not None:
                self._on_status(self.status())

    def status(self) -> EmulatorStatus:
        """The current status, with rates over the window since the previous call."""
        now = self._clock()
        fc = self.fc_now_s() if self._mono_open is not None else 0.0
        counts = dict(self._device_counts)
        rx = dict(self.scorer.counts)
        sent_hz, rx_hz = {}, {}
        if self._window is not None:
            w_now, w_fc, w_counts, w_rx = self._window
            if fc > w_fc:
                sent_hz = {k: (counts[k] - w_counts[k]) / (fc - w_fc) for k in counts}
            if now > w_now:
                rx_hz = {k: (rx.get(k, 0) - w_rx.get(k, 0)) / (now - w_now) for k in rx}
        self._window = (now, fc, counts, rx)
        late, self._late_window_max = self._late_window_max, 0.0
        t = self._t_played_s
        return EmulatorStatus(
            phase=self.phase, t_s=t, t_motion_s=None if t is None else t - self.hold_s, t_end_s=self.t_end_s,
            motion_start_s=self.hold_s,
            speedup=self.cfg.speedup, mode=self.scorer.mode, live=dict(self.scorer.live), sent_hz=sent_hz,
            received_hz=rx_hz, late_max_s=late, peer=self._peer_seen.is_set())

    def stop(self) -> None:
        """Ask a running flight to end early (the report is still written)."""
        self._stop.set()

    # --- run ----------------------------------------------------------------------
    async def _open_links(self) -> None:
        cfg = self.cfg
        scheme = cfg.target_url.partition(":")[0]
        if scheme == "udpout":
            self.fc_link = BoundUdpLink((cfg.bind_host, cfg.bind_port), _host_port(cfg.target_url), clock=self._clock,
                                        queue_size=cfg.rx_queue_size, max_tx_buffer_bytes=cfg.max_tx_buffer_bytes)
        else:
            self.fc_link = TransportLink(transport_for_url(cfg.target_url, clock=self._clock))
        await self.fc_link.open()
        if cfg.protocol == "serial-frames":
            for name, url in (("imu", cfg.imu_url), ("rvs", cfg.rvs_url), ("gnss", cfg.gnss_url)):
                link = TransportLink(transport_for_url(url, clock=self._clock))
                await link.open()
                self.device_links[name] = link

    async def _close_links(self) -> None:
        for link in [self.fc_link, *self.device_links.values()]:
            if link is not None:
                await link.close()

    async def run(self) -> dict:
        """Open the links, wait for the daemon if asked, play the flight, listen
        ``linger_s`` more, and return the report."""
        mono_start = self._clock()
        cpu_start = time.process_time()
        await self._open_links()
        self._mono_open = self._clock()
        try:
            async with asyncio.TaskGroup() as tg:
                background = [tg.create_task(c) for c in (self._receive(), self._housekeeping(), self._score_loop(),
                                                          self._status_loop())]
                try:
                    await self._fly()
                finally:
                    for task in background:
                        task.cancel()
        except BaseExceptionGroup as group:               # one failure: raise it as itself
            if len(group.exceptions) == 1:
                raise group.exceptions[0] from None
            raise
        finally:
            await self._close_links()
        self.scorer.flush()
        self.phase = "done"
        self.wall_s = self._clock() - mono_start
        self.cpu_s = time.process_time() - cpu_start
        return self.report()

    async def _fly(self) -> None:
        cfg = self.cfg
        self.phase = "waiting"
        if cfg.wait_peer_s > 0:
            try:
                await asyncio.wait_for(self._peer_seen.wait(), cfg.wait_peer_s)
            except TimeoutError:
                if cfg.require_peer:
                    raise PeerTimeout(f"no HEARTBEAT from the daemon within {cfg.wait_peer_s:g} s "
                                      f"(flight controller link {cfg.target_url})") from None
                log.warning("no HEARTBEAT from the daemon within %.3g s: flying anyway", cfg.wait_peer_s)
        first = asyncio.get_running_loop().run_in_executor(None, self._take_batch)
        await asyncio.wait([first])                      # the first samples are ready before t = 0
        self._mono_flight0 = self._clock()
        self._fc_flight0_s = self.fc_now_s()
        self.scorer.flight_started(self._fc_flight0_s)
        self.phase = "flying"
        await self._play(first)
        self.phase = "lingering"
        if cfg.linger_s > 0:
            try:
                await asyncio.wait_for(self._stop.wait(), cfg.linger_s)
            except TimeoutError:
                pass

    # --- report -------------------------------------------------------------------
    def distance_m(self, t0_s: float, t1_s: float) -> float:
        """Horizontal distance flown (m) between simulated times t0_s and t1_s (truth)."""
        if t1_s <= t0_s:
            return 0.0
        t = np.linspace(t0_s, t1_s, max(int((t1_s - t0_s) * 2) + 2, 3))
        v = self.traj.state_at(t).v_n_mps
        speed = np.hypot(v[:, 0], v[:, 1])
        return float(np.sum(0.5 * (speed[1:] + speed[:-1]) * np.diff(t)))

    def report(self) -> dict:
        """The emulator's report: what it played and how, the conversation with the daemon,
        and the scores (``sim_link.scoring``). Times ``t_s`` in simulated s from the start
        of play; the start of motion is ``motion_start_s``."""
        cfg, tl = self.cfg, self.scenario.timeline
        lost = tl.gnss_lost_s
        end = self._t_played_s or 0.0
        summary = self.scorer.summary()
        return {
            "scenario": self.scenario.name, "seed": cfg.seed, "protocol": cfg.protocol, "speedup": cfg.speedup,
            "target": cfg.target_url, "wall_s": self.wall_s, "cpu_s": self.cpu_s, "motion_start_s": self.hold_s,
            "t_end_s": self.t_end_s, "t_played_s": end, "completed": end >= self.t_end_s - 1.0,
            "paced_wall_s": self.paced_s,
            "timeline": {"gnss_on_s": tl.gnss_on_s, "gnss_lost_s": lost,
                         "gnss_outage": [[o.start_s, o.duration_s] for o in tl.gnss_outage],
                         "gnss_on_ground": cfg.gnss_on_ground and self.hold_s > 0,
                         "scenario_gnss_on_after_motion_s": cfg.scenario.timeline.gnss_on_s},
            "distance_m": self.distance_m(self.hold_s, end),
            "distance_after_gnss_loss_m": None if lost is None else self.distance_m(lost, end),
            "sent": {k: v.as_dict() for k, v in sorted(self.sent.items())},
            "send_lateness": {"sends_late": self.late["n"], "late_over_5ms": self.late["late_5ms"],
                              "late_over_50ms": self.late["late_50ms"], "max_s": self.late["max_s"],
                              "mean_late_s": self.late["sum_s"] / self.late["n"] if self.late["n"] else 0.0},
            "links": {"fc": getattr(self.fc_link, "stats", {}),
                      **{k: v.stats for k, v in self.device_links.items()}},
            "rx": self.rx_stats,
            "peer_seen": self._peer_seen.is_set(),
            "streams": {s.name: {"interval_s": s.interval_s, "achieved_hz": s.achieved_hz()}
                        for s in self.streams.values()},
            "stream_requests": list(self.requests),
            "commands": list(self.commands),
            "commands_total": self.commands_total,
            "reboots": list(self.reboots),
            "timesync": self.timesync,
            "clocks": {"fc_boot_s": cfg.clocks.fc_boot_s, "fc_at_flight_start_s": self._fc_flight0_s,
                       "gps_start_utc": cfg.clocks.gps_start_utc},
            **summary,
        }

    def write_report(self, out_dir: Path, report: dict | None = None) -> tuple[Path, Path]:
        """``out_dir/report.json`` and ``out_dir/errors.png``."""
        report = report or self.report()
        out_dir = Path(out_dir)
        js = write_json(report, out_dir / "report.json")
        png = write_plot(self.scorer, out_dir / "errors.png", t_end_s=self.t_end_s,
                         gnss_lost_s=self.scenario.timeline.gnss_lost_s,
                         title=f"KNS outputs vs truth: {self.scenario.name}, x{self.cfg.speedup:g}, seed {self.cfg.seed}")
        return js, png
