"""The daemon's conversation with a flight controller, over real loopback UDP and TCP.

The flight controller is scripted here with pymavlink (:class:`ScriptedFC`): HEARTBEAT
at 1 Hz, SYSTEM_TIME, the streams the daemon asks for with MAV_CMD_SET_MESSAGE_INTERVAL
(answered with COMMAND_ACK; some refused, some delivered slower than accepted, some acks
dropped), a stationary IMU (Earth rate and gravity) and GNSS fixes on a script of its
device time, GPS_GLOBAL_ORIGIN echoing SET_GPS_GLOBAL_ORIGIN, and a reboot (a HEARTBEAT
gap, the streams back to their defaults, time_boot_ms starting again). The daemon
(:class:`~kns_service.app.App`) runs in the same event loop on its real transports.

GIVEN a configuration per test (profile, FC link kinds, rates)
WHEN the scripted FC plays its part for a few seconds
THEN the requests, acknowledgements, reports, origin and outputs are exactly as listed in
SPEC 4.2 and docs/autopilots.md.
"""
from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import socket
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from kns_service.app import App
from kns_service.config import parse_config_text
from kns_service.mavlink_out import ned_from_origin_m
from kns_service.nav.earth import OMEGA_IE_RADPS, gravity_scalar_mps2

G = mavlink
LOOPBACK = Path(__file__).resolve().parents[2] / "config" / "loopback.toml"
LAT_DEG, LON_DEG, H_M = 47.0, 8.0, 500.0
SET_INTERVAL = G.MAV_CMD_SET_MESSAGE_INTERVAL
NAME_OF_ID = {v.id: v.msgname for v in G.mavlink_map.values()}


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ScriptedFC:
    """A flight controller (system 1, component 1, ArduPilot) scripted with pymavlink.

    Its device clock runs ``speedup`` times faster than the monotonic clock; stream
    intervals are in device seconds. ``refuse``: messages whose SET_MESSAGE_INTERVAL is
    DENIED; ``cap_hz``: messages accepted at any rate but delivered at most this fast
    (device Hz); ``drop_acks``: so many SET_MESSAGE_INTERVAL commands go unanswered first;
    ``gnss(dev_s)``: whether GPS_RAW_INT carries a 3-D fix then."""

    DEFAULTS = {"SYSTEM_TIME": 1.0}

    def __init__(self, *, speedup: float = 1.0, refuse=(), cap_hz=None, drop_acks: int = 0,
                 gnss=lambda dev_s: False, echo_origin: bool = True):
        self.mav = G.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = G.MAVLink(None)
        self.rx.robust_parsing = True
        self.speedup, self.refuse, self.cap_hz = speedup, set(refuse), dict(cap_hz or {})
        self.drop_acks, self.gnss, self.echo_origin = drop_acks, gnss, echo_origin
        self.got: list[tuple[float, object]] = []          # (monotonic s, message) from the daemon
        self.intervals: dict[str, float] = dict(self.DEFAULTS)
        self.sent: dict[str, int] = {}
        self.silent = False
        self._boot_mono = time.monotonic()
        self._boot_offset_s = 100.0
        self._next: dict[str, float] = {}
        self._write = None
        self.lat_rad, self.lon_rad = math.radians(LAT_DEG), math.radians(LON_DEG)

    # --- clock and streams ----------------------------------------------------------
    def dev_s(self) -> float:
        return self._boot_offset_s + self.speedup * (time.monotonic() - self._boot_mono)

    def reboot(self, *, boot_s: float = 0.5) -> None:
        """Streams back to their defaults and time_boot_ms from ``boot_s`` again."""
        self.intervals = dict(self.DEFAULTS)
        self._next.clear()
        self._boot_mono, self._boot_offset_s = time.monotonic(), boot_s

    def send(self, msg) -> None:
        if self._write is None or self.silent:
            return
        self._write(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        self.sent[msg.get_type()] = self.sent.get(msg.get_type(), 0) + 1

    def _emit(self, name: str, dev_s: float) -> None:
        m, us = self.mav, int(dev_s * 1e6)
        if name == "HIGHRES_IMU":
            w = (OMEGA_IE_RADPS * math.cos(self.lat_rad), 0.0, -OMEGA_IE_RADPS * math.sin(self.lat_rad))
            g = gravity_scalar_mps2(self.lat_rad, H_M)
            self.send(m.highres_imu_encode(us, 0.0, 0.0, -g, *w, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 25.0, 0x3F))
        elif name == "GPS_RAW_INT":
            if self.gnss(dev_s):
                self.send(m.gps_raw_int_encode(us, G.GPS_FIX_TYPE_3D_FIX, int(LAT_DEG * 1e7),
                                               int(LON_DEG * 1e7), int(H_M * 1e3), 80, 120, 0, 0, 12,
                                               alt_ellipsoid=int(H_M * 1e3), h_acc=1000, v_acc=2000,
                                               vel_acc=200))
            else:
                self.send(m.gps_raw_int_encode(us, G.GPS_FIX_TYPE_NO_FIX, 0, 0, 0, 0xFFFF, 0xFFFF,
                                               0xFFFF, 0xFFFF, 0))
        elif name == "DISTANCE_SENSOR":
            self.send(m.distance_sensor_encode(us // 1000, 20, 5000, 1000, G.MAV_DISTANCE_SENSOR_RADAR, 0,
                                               G.MAV_SENSOR_ROTATION_PITCH_270, 255))
        elif name == "SYSTEM_TIME":
            self.send(m.system_time_encode(int(time.time() * 1e6), int(dev_s * 1e3)))
        elif name == "TIMESYNC":
            self.send(m.timesync_encode(0, int(dev_s * 1e9)))

    async def run(self) -> None:
        """HEARTBEAT at 1 Hz (wall) and the streams at their device intervals."""
        next_hb = 0.0
        while True:
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + 1.0
                self.send(self.mav.heartbeat_encode(G.MAV_TYPE_FIXED_WING, G.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                    0, 0, G.MAV_STATE_STANDBY))
            dev = self.dev_s()
            for name, interval in list(self.intervals.items()):
                interval = max(interval, 1.0 / self.cap_hz.get(name, math.inf))
                nxt = self._next.get(name, dev)
                if dev - nxt > 50 * interval:          # a long stall: start again from now
                    nxt = dev
                while nxt <= dev:
                    self._emit(name, nxt)
                    nxt += interval
                self._next[name] = nxt
            await asyncio.sleep(0.004)

    # --- the daemon's messages ---------------------------------------------------------
    def feed(self, data: bytes) -> None:
        for msg in self.rx.parse_buffer(data) or []:
            if msg.get_type() == "BAD_DATA":
                continue
            self.got.append((time.monotonic(), msg))
            self._handle(msg)

    def _handle(self, msg) -> None:
        name, m = msg.get_type(), self.mav
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if name == "COMMAND_LONG" and msg.command == SET_INTERVAL:
            stream = NAME_OF_ID.get(int(msg.param1), "?")
            if self.drop_acks > 0:
                self.drop_acks -= 1
                return
            result = G.MAV_RESULT_DENIED if stream in self.refuse else G.MAV_RESULT_ACCEPTED
            if result == G.MAV_RESULT_ACCEPTED:
                self.intervals[stream] = msg.param2 * 1e-6
            self.send(m.command_ack_encode(msg.command, result, 0, 0, *src))
        elif name == "COMMAND_LONG" and msg.command == G.MAV_CMD_REQUEST_MESSAGE:
            # the origin asked for: none (ArduPilot before its EKF has one)
            self.send(m.command_ack_encode(msg.command, G.MAV_RESULT_FAILED, 0, 0, *src))
        elif name == "COMMAND_INT":
            self.send(m.command_ack_encode(msg.command, G.MAV_RESULT_ACCEPTED, 0, 0, *src))
        elif name == "SET_GPS_GLOBAL_ORIGIN" and self.echo_origin:
            self.send(m.gps_global_origin_encode(msg.latitude, msg.longitude, msg.altitude,
                                                 int(self.dev_s() * 1e6)))
        elif name == "TIMESYNC" and msg.tc1 == 0:
            self.send(m.timesync_encode(int(self.dev_s() * 1e9), msg.ts1))

    def messages(self, name: str, since_s: float = -math.inf) -> list:
        return [msg for t, msg in self.got if msg.get_type() == name and t >= since_s]

    def interval_requests(self, since_s: float = -math.inf) -> list:
        return [msg for msg in self.messages("COMMAND_LONG", since_s) if msg.command == SET_INTERVAL]

    def statustexts(self) -> list[str]:
        """STATUSTEXT texts, chunks (same non-zero id) joined."""
        out, ids = [], []
        for msg in self.messages("STATUSTEXT"):
            if msg.id and ids and ids[-1] == msg.id:
                out[-1] += msg.text
            else:
                out.append(msg.text)
                ids.append(msg.id)
        return out


class _UdpPeer(asyncio.DatagramProtocol):
    def __init__(self, fc: ScriptedFC):
        self.fc = fc

    def connection_made(self, transport):
        self.fc._write = transport.sendto

    def datagram_received(self, data, addr):
        self.fc.feed(data)


def daemon_config(url: str, *, kinds: str, imu_rate_hz: float = 100.0, output: str = "",
                  autopilot: str = "", fusion: str = "", alignment: str = "") -> str:
    # the INS needs an IMU input: a silent KNS IMU when the FC link does not provide it
    imu = "" if "imu" in kinds else f"""
[[input]]
name = "imu"
url = "udp:127.0.0.1:{free_udp_port()}"
protocol = "kns-frames"
kinds = ["imu"]
"""
    return f"""
[[input]]
name = "fc"
url = "{url}"
fc = true
kinds = {kinds}
mavlink.allowed_systems = [1]
{imu}

[fusion]
imu_rate_hz = {imu_rate_hz}
{fusion}

[fusion.alignment]
static_s = 1.0
heading_source = "config"
{alignment}

[timing]
reorder_window_s = 0.02

[output]
heartbeat_rate_hz = 2.0
{output}

[autopilot]
heartbeat_timeout_s = 1.2
ack_timeout_s = 0.3
command_retries = 2
rate_window_s = 1.0
{autopilot}

[health]
log_period_s = 0.0
"""


@contextlib.asynccontextmanager
async def conversation(fc: ScriptedFC, make_config, transport: str = "udp"):
    """The daemon configured by ``make_config(url)`` and ``fc`` talking over ``transport``;
    yields the App. Both are stopped on exit."""
    loop = asyncio.get_running_loop()
    closers = []
    if transport == "udp":
        port = free_udp_port()
        cfg = parse_config_text(make_config(f"udp:127.0.0.1:{port}"))
        app = App(cfg)
        daemon = asyncio.create_task(app.run())
        await asyncio.wait_for(app.ready.wait(), 10.0)
        tr, _ = await loop.create_datagram_endpoint(lambda: _UdpPeer(fc), remote_addr=("127.0.0.1", port))
        closers.append(tr.close)
    else:
        async def serve(reader, writer):
            fc._write = writer.write
            while data := await reader.read(65536):
                fc.feed(data)
        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        closers.append(server.close)
        port = server.sockets[0].getsockname()[1]
        app = App(parse_config_text(make_config(f"tcp:127.0.0.1:{port}")))
        daemon = asyncio.create_task(app.run())
        await asyncio.wait_for(app.ready.wait(), 10.0)
    player = asyncio.create_task(fc.run())
    try:
        yield app
    finally:
        player.cancel()
        app.request_stop("test over")
        await asyncio.wait_for(daemon, 10.0)
        for close in closers:
            close()


async def until(pred, timeout_s: float, what: str) -> None:
    """Wait for ``pred()`` at most ``timeout_s`` (wall); fail naming ``what``."""
    t_end = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        await asyncio.sleep(0.02)


def requested(fc: ScriptedFC, since_s: float = -math.inf) -> dict[str, float]:
    """{message name: requested rate Hz} of the SET_MESSAGE_INTERVAL commands received."""
    return {NAME_OF_ID[int(m.param1)]: 1e6 / m.param2 for m in fc.interval_requests(since_s)}


STREAMS_100HZ = {"HIGHRES_IMU": 100.0, "GPS_RAW_INT": 5.0, "DISTANCE_SENSOR": 10.0,
                 "SYSTEM_TIME": 1.0, "TIMESYNC": 1.0}


# --- stream requests -----------------------------------------------------------------------
@pytest.mark.parametrize("transport", ["udp", "tcp"])
def test_stream_requests_acknowledged_and_rates_measured(transport):
    fc = ScriptedFC()

    def cfg(url):
        return daemon_config(url, kinds='["imu", "gnss", "radar"]')

    async def main():
        async with conversation(fc, cfg, transport) as app:
            ap = app.autopilot
            await until(lambda: all(st.state == "accepted" for st in ap.streams), 4.0, "every ack")
            await until(lambda: all(math.isfinite(ap.measured_hz(st.spec.name)) and
                                    ap.measured_hz(st.spec.name) > 0.8 * st.spec.rate_hz
                                    for st in ap.streams if st.spec.rate_hz >= 5.0), 4.0, "rates")
            return app.stats()["autopilot"]

    stats = asyncio.run(main())
    # exactly the streams the FC link's kinds need, at the configured rates, to the FC
    assert requested(fc) == STREAMS_100HZ
    for m in fc.interval_requests():
        assert (m.target_system, m.target_component) == (1, 1)
        assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 191)
        assert m.confirmation == 0                     # every one answered at the first try
    c = stats["counters"]
    assert c["acks_accepted"] == 5 and c["acks_refused"] == 0 and c["retries"] == 0
    assert c["no_ack"] == 0 and c["reboots"] == 0 and c["sessions"] == 1
    for name, st in stats["streams"].items():
        assert st["state"] == "accepted" and st["result"] == "MAV_RESULT_ACCEPTED"
        assert 0.0 < st["ack_rtt_ms"] < 250.0
    imu = stats["streams"]["HIGHRES_IMU"]["measured_hz"]
    assert 80.0 < imu < 120.0, imu
    for name in ("GPS_RAW_INT", "DISTANCE_SENSOR"):          # +-1.5 messages over the 1 s window
        assert abs(stats["streams"][name]["measured_hz"] - STREAMS_100HZ[name]) <= 0.2 * STREAMS_100HZ[name] + 1.5
    print(f"\n{transport}: ack round trips (ms) "
          + ", ".join(f"{n} {s['ack_rtt_ms']:.1f}" for n, s in stats["streams"].items())
          + "; measured Hz " + ", ".join(f"{n} {s['measured_hz']:.1f}" for n, s in stats["streams"].items()))


def test_refused_and_low_rates_reported(caplog):
    caplog.set_level(logging.INFO, logger="kns_service.app")
    fc = ScriptedFC(refuse={"DISTANCE_SENSOR"}, cap_hz={"HIGHRES_IMU": 30.0})

    def cfg(url):
        return daemon_config(url, kinds='["imu", "gnss", "radar"]')

    async def main():
        async with conversation(fc, cfg, "tcp") as app:
            await until(lambda: app.autopilot.counters.rates_low >= 1, 5.0, "the low IMU rate report")
            await until(lambda: any("too slow to" in t for t in fc.statustexts()), 2.0, "its STATUSTEXT")
            return app.stats()["autopilot"]

    stats = asyncio.run(main())
    c, streams = stats["counters"], stats["streams"]
    assert c["acks_refused"] == 1 and c["acks_accepted"] == 4 and c["rates_low"] == 1
    assert streams["DISTANCE_SENSOR"]["state"] == "refused"
    assert streams["DISTANCE_SENSOR"]["result"] == "MAV_RESULT_DENIED"
    assert streams["HIGHRES_IMU"]["state"] == "accepted" and streams["HIGHRES_IMU"]["low"]
    assert 20.0 < streams["HIGHRES_IMU"]["measured_hz"] < 40.0
    texts = fc.statustexts()
    assert "KNS: DISTANCE_SENSOR at 10 Hz refused (DENIED)" in texts
    low = [t for t in texts if t.startswith("KNS: HIGHRES_IMU") and t.endswith("/100 Hz: too slow to navigate")]
    assert len(low) == 1, texts
    sev = {m.text: m.severity for m in fc.messages("STATUSTEXT")}
    assert sev[low[0]] == G.MAV_SEVERITY_ERROR
    logged = {r.getMessage(): r.levelno for r in caplog.records}
    assert logged["KNS: DISTANCE_SENSOR at 10 Hz refused (DENIED)"] == logging.WARNING
    assert logged[low[0]] == logging.ERROR


def test_unanswered_request_retried_a_bounded_number_of_times():
    fc = ScriptedFC(drop_acks=100)                 # an autopilot that never answers

    def cfg(url):
        return daemon_config(url, kinds="[]", autopilot="streams.system_time_hz = 2.0")

    async def main():
        async with conversation(fc, cfg) as app:
            await until(lambda: app.autopilot.counters.no_ack >= 2, 5.0, "giving up")
            await asyncio.sleep(0.5)
            return app.stats()["autopilot"]

    stats = asyncio.run(main())
    reqs = fc.interval_requests()
    # TIMESYNC only (kinds = []; system_time asked at 2 Hz), each sent 1 + command_retries times
    # with the confirmation number counting the re-sends
    by_stream = {}
    for m in reqs:
        by_stream.setdefault(NAME_OF_ID[int(m.param1)], []).append(m.confirmation)
    assert by_stream == {"SYSTEM_TIME": [0, 1, 2], "TIMESYNC": [0, 1, 2]}
    c = stats["counters"]
    assert c["no_ack"] == 2 and c["retries"] == 4 and c["commands_sent"] == 6
    assert {s["state"] for s in stats["streams"].values()} == {"no_ack"}
    assert sum("no ack for SYSTEM_TIME at 2 Hz after 3 tries" in t for t in fc.statustexts()) == 1


def test_streams_asked_again_after_reboot():
    fc = ScriptedFC()

    def cfg(url):
        return daemon_config(url, kinds='["gnss"]')

    async def main():
        async with conversation(fc, cfg) as app:
            ap = app.autopilot
            await until(lambda: all(st.state == "accepted" for st in ap.streams), 4.0, "the acks")
            # 1. a reboot seen as a HEARTBEAT gap (1.5 s > heartbeat_timeout_s 1.2 s)
            fc.silent = True
            await until(lambda: ap.counters.heartbeat_lost == 1, 3.0, "the heartbeat loss")
            fc.reboot(boot_s=fc.dev_s())          # its clock goes on: only the gap tells
            t_back = time.monotonic()
            fc.silent = False
            await until(lambda: len(fc.interval_requests(t_back)) == 3
                        and all(st.state == "accepted" for st in ap.streams), 4.0, "the re-requests")
            assert ap.counters.reboots == 1
            # 2. a reboot seen in SYSTEM_TIME only (time_boot_ms going back, no gap)
            await asyncio.sleep(1.2)                        # a SYSTEM_TIME after the re-request
            fc.reboot()
            t_back2 = time.monotonic()
            await until(lambda: len(fc.interval_requests(t_back2)) == 3
                        and all(st.state == "accepted" for st in ap.streams), 4.0, "the second re-requests")
            return app.stats()["autopilot"]

    stats = asyncio.run(main())
    c = stats["counters"]
    assert c["reboots"] == 2 and c["sessions"] == 3 and c["heartbeat_lost"] == 1
    assert requested(fc) == {"GPS_RAW_INT": 5.0, "SYSTEM_TIME": 1.0, "TIMESYNC": 1.0}
    assert len(fc.interval_requests()) == 9                      # 3 sessions x 3 streams
    texts = fc.statustexts()
    assert any(t.startswith("KNS: autopilot heartbeat lost") for t in texts)
    assert any("autopilot reboot (heartbeat back after" in t for t in texts)
    assert any("autopilot reboot (boot time went back" in t for t in texts)


# --- origin and profiles ---------------------------------------------------------------------
SPEEDUP = 10.0          # the FC's device clock (the fusion timeline) runs 10x faster
IMU_HZ = 20.0           # device Hz: 200 messages per wall second


def _flying_config(url, profile: str, output: str = "", autopilot: str = "") -> str:
    return daemon_config(url, kinds='["imu", "gnss"]', imu_rate_hz=IMU_HZ,
                         output=output, autopilot=f'profile = "{profile}"\n{autopilot}')


def _message_types(fc: ScriptedFC) -> set[str]:
    return {msg.get_type() for _, msg in fc.got}


def test_ardupilot_profile_origin_once_frames_and_messages():
    fc = ScriptedFC(speedup=SPEEDUP, gnss=lambda dev_s: True)

    def cfg(url):
        return _flying_config(url, "ardupilot")

    async def main():
        async with conversation(fc, cfg) as app:
            await until(lambda: app.autopilot.origin_state == "confirmed", 6.0, "the origin echo")
            await until(lambda: len(fc.messages("ODOMETRY")) > 20, 3.0, "ODOMETRY")
            fc.silent = True
            await until(lambda: app.autopilot.counters.heartbeat_lost == 1, 3.0, "the heartbeat loss")
            fc.reboot(boot_s=fc.dev_s())        # the IMU clock (the fusion timeline) goes on
            fc.silent = False
            await until(lambda: len(fc.messages("SET_GPS_GLOBAL_ORIGIN")) == 2
                        and app.autopilot.origin_state == "confirmed", 4.0, "the origin again")
            await asyncio.sleep(0.5)
            return app.stats()["autopilot"], app.pipeline.output.origin

    stats, origin = asyncio.run(main())
    # the origin: sent once per autopilot session, the ODOMETRY frame's own origin, to the FC
    origins = fc.messages("SET_GPS_GLOBAL_ORIGIN")
    assert len(origins) == 2 and stats["counters"]["origin_sent"] == 2
    lat, lon, h = origin
    for o in origins:
        assert o.target_system == 1
        assert (o.latitude, o.longitude, o.altitude) == (round(math.degrees(lat) * 1e7),
                                                         round(math.degrees(lon) * 1e7), round(h * 1e3))
    # no home by default: ArduPilot would keep it (arming no longer resets it, RTL goes there)
    assert [m for m in fc.messages("COMMAND_INT") if m.command == G.MAV_CMD_DO_SET_HOME] == []
    assert stats["counters"]["origin_confirmed"] == 2 and stats["counters"]["origin_mismatch"] == 0
    # ODOMETRY as ArduPilot takes it: LOCAL_FRD / BODY_FRD, at the profile's default 30 Hz
    odo = fc.messages("ODOMETRY")
    assert {(m.frame_id, m.child_frame_id) for m in odo} == {(G.MAV_FRAME_LOCAL_FRD, G.MAV_FRAME_BODY_FRD)}
    assert {m.estimator_type for m in odo} == {G.MAV_ESTIMATOR_TYPE_VIO}
    assert all(0 < m.quality <= 100 for m in odo)
    # the local frame's origin is the one sent: ODOMETRY position == GLOBAL_POSITION_INT's
    gp = fc.messages("GLOBAL_POSITION_INT")[-1]
    n, e, _ = ned_from_origin_m(math.radians(gp.lat * 1e-7), math.radians(gp.lon * 1e-7), h,
                                (math.radians(origins[0].latitude * 1e-7),
                                 math.radians(origins[0].longitude * 1e-7), h))
    assert abs(odo[-1].x - n) < 0.5 and abs(odo[-1].y - e) < 0.5
    # the profile's message set: no GPS_INPUT (rate 0 here), ESTIMATOR_STATUS at 1 Hz
    assert _message_types(fc) == {"HEARTBEAT", "COMMAND_LONG", "TIMESYNC", "STATUSTEXT",
                                  "SET_GPS_GLOBAL_ORIGIN", "ODOMETRY", "GLOBAL_POSITION_INT",
                                  "ESTIMATOR_STATUS"}
    hb = fc.messages("HEARTBEAT")[-1]
    assert (hb.type, hb.autopilot, hb.get_srcComponent()) == (G.MAV_TYPE_ONBOARD_CONTROLLER,
                                                              G.MAV_AUTOPILOT_INVALID, 191)


def test_ardupilot_as_gps_sends_gps_input_and_no_origin():
    fc = ScriptedFC(speedup=SPEEDUP, gnss=lambda dev_s: True)

    def cfg(url):       # GPS1_TYPE=14: the autopilot's GPS is ours, not fused back
        return daemon_config(url, kinds='["imu"]', imu_rate_hz=IMU_HZ, output="gps_input_rate_hz = 5.0",
                             autopilot='profile = "ardupilot"',
                             alignment=f"position = [{LAT_DEG}, {LON_DEG}, {H_M}]")

    async def main():
        async with conversation(fc, cfg) as app:
            await until(lambda: len(fc.messages("GPS_INPUT")) >= 5, 6.0, "GPS_INPUT")
            await asyncio.sleep(0.5)
            return app.stats()["autopilot"]

    stats = asyncio.run(main())
    assert stats["origin"]["state"] == "off" and not fc.messages("SET_GPS_GLOBAL_ORIGIN")
    assert {"GPS_INPUT", "ODOMETRY", "GLOBAL_POSITION_INT", "ESTIMATOR_STATUS"} <= _message_types(fc)
    assert {m.fix_type for m in fc.messages("GPS_INPUT")} == {G.GPS_FIX_TYPE_3D_FIX}


@pytest.mark.parametrize("profile, output, frame, estimator", [
    ("px4", "", G.MAV_FRAME_LOCAL_NED, G.MAV_ESTIMATOR_TYPE_VISION),
    ("px4", 'odometry_frame = "LOCAL_FRD"\nestimator_type = "VIO"', G.MAV_FRAME_LOCAL_FRD,
     G.MAV_ESTIMATOR_TYPE_VIO),
    ("generic", 'odometry_frame = "LOCAL_NED"\nestimator_type = "GPS_INS"', G.MAV_FRAME_LOCAL_NED,
     G.MAV_ESTIMATOR_TYPE_GPS_INS),
])
def test_profile_frames_estimator_and_messages(profile, output, frame, estimator):
    fc = ScriptedFC(speedup=SPEEDUP, gnss=lambda dev_s: True)

    def cfg(url):
        return _flying_config(url, profile, output=output)

    async def main():
        async with conversation(fc, cfg, "tcp") as app:
            await until(lambda: len(fc.messages("ODOMETRY")) > 20, 6.0, "ODOMETRY")
            await asyncio.sleep(1.2)                    # an ESTIMATOR_STATUS at 1 Hz
            return app.cfg

    daemon_cfg = asyncio.run(main())
    odo = fc.messages("ODOMETRY")
    assert {(m.frame_id, m.child_frame_id, m.estimator_type) for m in odo} == {(frame, G.MAV_FRAME_BODY_FRD,
                                                                                estimator)}
    # exactly these messages: no GPS_INPUT, no origin; ESTIMATOR_STATUS by the px4 profile's default
    types = _message_types(fc)
    common = {"HEARTBEAT", "COMMAND_LONG", "TIMESYNC", "STATUSTEXT", "ODOMETRY", "GLOBAL_POSITION_INT"}
    if profile == "px4":
        assert daemon_cfg.output.odometry_rate_hz == 50.0 and types == common | {"ESTIMATOR_STATUS"}
    else:                                              # generic: today's defaults, no status
        assert daemon_cfg.output.estimator_status_rate_hz == 0.0 and types == common
    st = fc.messages("ESTIMATOR_STATUS")
    if st:                                             # GNSS fused: its test ratios, finite
        assert all(m.pos_horiz_accuracy > 0.0 for m in st)
        assert any(m.vel_ratio > 0.0 for m in st) and all(m.vel_ratio < 1.0 for m in st)


# --- quiet while invalid, resumption with a bumped reset_counter -------------------------------
def test_odometry_quiet_while_too_uncertain_then_resumes_with_bumped_reset_counter():
    # GNSS for 10 device s, then none until 60 s: the inertial coast's covariance grows past
    # output.max_sigma_h_m (1.3 m; the aided sigma is 1.12 m) after about 35 s of it
    fc = ScriptedFC(speedup=SPEEDUP, gnss=lambda dev_s: not 110.0 <= dev_s < 160.0)

    def cfg(url):
        return _flying_config(url, "ardupilot", output="max_sigma_h_m = 1.3")

    async def main():
        async with conversation(fc, cfg) as app:
            await until(lambda: fc.dev_s() > 175.0, 10.0, "the script")
            return app.stats()

    stats = asyncio.run(main())
    arrivals = [(t, m) for t, m in fc.got if m.get_type() == "ODOMETRY"]
    gaps = [(b[0] - a[0], a[1], b[1]) for a, b in zip(arrivals, arrivals[1:])]
    dt, before, after = max(gaps, key=lambda g: g[0])
    assert dt > 0.5                                      # >= 5 device s of silence
    assert after.reset_counter > before.reset_counter    # resuming is a discontinuity
    assert stats["outputs"]["quiet_episodes"] == 1 and stats["outputs"]["suppressed_invalid"] > 10
    # quality follows the covariance: it falls during the coast, and is back after
    q = [m.quality for _, m in arrivals]
    assert before.quality < max(q[:20]) and after.quality >= before.quality
    texts = fc.statustexts()
    assert any(t.startswith("KNS gnss->inertial") for t in texts)
    assert any(t.startswith("KNS inertial->gnss") for t in texts)


# --- the emulator as the flight controller ---------------------------------------------------
def test_emulator_plays_the_flight_controller_refusal_and_reboot(tmp_path):
    from sim_link.emulator import Emulator, EmulatorConfig
    from sim_link.scenario import load_scenario
    fc_port, emu_port = free_udp_port(), free_udp_port()
    text = LOOPBACK.read_text().replace("127.0.0.1:14550", f"127.0.0.1:{fc_port}")
    for default in (14560, 14561, 14562):
        text = text.replace(f"127.0.0.1:{default}", f"127.0.0.1:{free_udp_port()}")
    text = text.replace('heading_source = "gnss"', 'heading_source = "gnss"\nstatic_s = 3.0')
    text += "\n[autopilot]\n" if "[autopilot]" not in text else ""
    text = text.replace('profile = "ardupilot"', 'profile = "ardupilot"\nheartbeat_timeout_s = 1.0')
    scn = load_scenario("paper-rvs")
    emu_cfg = EmulatorConfig(scenario=scn, duration_s=17.0, speedup=5.0, target_url=f"udpout:127.0.0.1:{fc_port}",
                             bind_port=emu_port, ground_hold_s=5.0, wait_peer_s=10.0, require_peer=True,
                             linger_s=1.0, refuse_streams=("DISTANCE_SENSOR",), reboot_at_s=8.0,
                             reboot_gap_s=5.0)

    class Keeping(Emulator):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            self.texts: list[str] = []

        def _handle(self, msg, fc_rx_s):
            if msg.get_type() == "STATUSTEXT":
                self.texts.append(msg.text)
            super()._handle(msg, fc_rx_s)

    async def main():
        app = App(parse_config_text(text))
        daemon = asyncio.create_task(app.run())
        await asyncio.wait_for(app.ready.wait(), 10.0)
        emu = Keeping(emu_cfg)
        try:
            report = await asyncio.wait_for(emu.run(), 30.0)
        finally:
            app.request_stop("flight over")
            await asyncio.wait_for(daemon, 10.0)
        return report, app.stats()["autopilot"], emu.texts

    report, stats, texts = asyncio.run(main())
    assert len(report["reboots"]) == 1
    t_reboot = report["reboots"][0]["t_s"] + 5.0           # simulated s from the start of play
    reqs = report["stream_requests"]
    before = {r["message"]: r["result"] for r in reqs if r["t_s"] is None or r["t_s"] < t_reboot}
    after = {r["message"]: r["result"] for r in reqs if r["t_s"] is not None and r["t_s"] > t_reboot}
    expected = {"HIGHRES_IMU": "MAV_RESULT_ACCEPTED", "DISTANCE_SENSOR": "MAV_RESULT_DENIED",
                "OPTICAL_FLOW": "MAV_RESULT_ACCEPTED", "ATTITUDE": "MAV_RESULT_ACCEPTED",
                "SYSTEM_TIME": "MAV_RESULT_ACCEPTED"}      # no TIMESYNC stream of ArduPilot
    assert before == expected and after == expected
    origins = [c for c in report["commands"] if c.get("message") == "SET_GPS_GLOBAL_ORIGIN"]
    assert len(origins) == 2 and origins[0]["lat_e7"] == origins[1]["lat_e7"]
    assert report["origin"]["source"] == "SET_GPS_GLOBAL_ORIGIN"      # the scorer used it
    c = stats["counters"]
    # refused: DISTANCE_SENSOR before and after the reboot, and the first request for an origin
    # (the emulated autopilot had none yet)
    assert c["reboots"] == 1 and c["acks_refused"] == 3 and c["origin_confirmed"] == 2
    assert "KNS: DISTANCE_SENSOR at 10 Hz refused (DENIED)" in texts
    from kns_service.commands.emulate import origin_lines
    lines = origin_lines(report)
    assert lines[0].startswith("origin set by the daemon") and "2 time(s)" in lines[0]
    assert lines[-1].startswith("simulated autopilot reboot at")
    # the demo's summary of the daemon's side, from its stats file
    import json

    from kns_service.commands.demo import autopilot_lines
    (tmp_path / "stats.json").write_text(json.dumps({"autopilot": stats}))
    head, counts = autopilot_lines(tmp_path / "stats.json")
    assert head.startswith("daemon's autopilot link (1/1): HIGHRES_IMU 100 Hz accepted (")
    assert "DISTANCE_SENSOR 10 Hz refused" in head
    assert "3 refused" in counts and "reboots 1" in counts and "origin confirmed (sent 2, confirmed 2)" in counts
