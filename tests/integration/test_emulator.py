"""The device emulator on real loopback sockets: what it sends (decoded with pymavlink and
with our codecs), rates and timestamps under speedup, the flight controller's side of the
stream-request conversation, the serial-frame devices, pacing against an injected clock,
and the scorer against a scripted daemon whose errors are known."""
from __future__ import annotations

import asyncio
import heapq
import math
import socket
from dataclasses import replace

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.codecs.kns_frames import KnsFrameCodec
from drivers.codecs.mavlink import MavlinkCodec
from drivers.codecs.ubx import UbxCodec
from drivers.counters import Reason
from drivers.samples import DopplerVelocity, GnssFix, ImuSample, RadarAltitude
from kns_service.mavlink_out import from_upper_triangle
from kns_service.nav import earth
from kns_service.nav.attitude import euler_to_dcm, euler_to_quat
from sim_link.emulator import (GPS_EPOCH_UNIX_S, GPS_MINUS_UTC_S, WEEK_S, Emulator, EmulatorConfig,
                               ground_hold)
from sim_link.scenario import load_scenario
from sim_link.scoring import ClockMap, mode_from_text
from sim_link.stream import SimulatedFlight

HOLD_S = 3.0
RUN_TIMEOUT_S = 30.0


def short_scenario(duration_s: float = 30.0, gnss_on_s: float = 5.0, gnss_lost_s: float = 20.0):
    """paper-rvs cut short: the take-off run, then level flight; GNSS from
    ``gnss_on_s`` to ``gnss_lost_s`` (s from the start of motion)."""
    scn = load_scenario("paper-rvs")
    traj = replace(scn.trajectory, segment=scn.trajectory.segment[:1], duration_s=duration_s)
    tl = replace(scn.timeline, gnss_on_s=gnss_on_s, gnss_lost_s=gnss_lost_s)
    return replace(scn, trajectory=traj, timeline=tl)


async def bind(factory):
    """A datagram endpoint of ``factory`` on an ephemeral loopback port with a 4 MB receive
    buffer (a loaded test machine must not lose datagrams in the kernel)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    sock.bind(("127.0.0.1", 0))
    _, proto = await asyncio.get_running_loop().create_datagram_endpoint(factory, sock=sock)
    return proto


class FramesSink(asyncio.DatagramProtocol):
    """A device port of the daemon: records the datagrams with their receive times."""

    def __init__(self):
        self.rx: list[tuple[float, bytes]] = []
        self.transport = None

    def connection_made(self, transport):
        self.transport = transport

    @property
    def port(self) -> int:
        return self.transport.get_extra_info("sockname")[1]

    def datagram_received(self, data, addr):
        self.rx.append((asyncio.get_running_loop().time(), data))

    def close(self):
        self.transport.close()


class Peer(FramesSink):
    """The daemon's end of the flight-controller link: a UDP socket on an ephemeral port
    that records every datagram with its receive time and answers the last sender."""

    def __init__(self):
        super().__init__()
        self.addr = None
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self.decoded: list[tuple[float, object]] = []
        self.on_message = None

    @classmethod
    async def open(cls):
        return await bind(cls)

    def datagram_received(self, data, addr):
        t = asyncio.get_running_loop().time()
        self.addr = addr
        self.rx.append((t, data))
        for m in self._parser.parse_buffer(data) or []:
            self.decoded.append((t, m))
            if self.on_message is not None:
                self.on_message(m, t)

    def send(self, msg) -> None:
        if self.addr is not None:
            self.transport.sendto(msg.pack(self.mav), self.addr)
            self.mav.seq = (self.mav.seq + 1) % 256

    def of_type(self, name: str):
        return [(t, m) for t, m in self.decoded if m.get_type() == name]


def run(coro, timeout_s: float = RUN_TIMEOUT_S):
    return asyncio.run(asyncio.wait_for(coro, timeout_s))


def config(scn, peer_port: int, **kw) -> EmulatorConfig:
    base = dict(scenario=scn, seed=3, target_url=f"udpout:127.0.0.1:{peer_port}", bind_port=0, ground_hold_s=HOLD_S,
                linger_s=0.2, status_period_s=0.2)
    base.update(kw)
    return EmulatorConfig(**base)


def expected_samples(scn, seed: int, hold_s: float = HOLD_S):
    """The samples the emulator plays, from the same realization."""
    sim = SimulatedFlight(ground_hold(scn, hold_s, gnss_on_ground=True), seed=seed)
    imu, gnss, rvs = [], [], []
    alt = None
    for t, s in sim.samples():
        if isinstance(s, ImuSample):
            imu.append(s)
        elif isinstance(s, GnssFix):
            gnss.append(s)
        elif isinstance(s, RadarAltitude):
            alt = s
        elif isinstance(s, DopplerVelocity):
            rvs.append((alt, s))
    return sim, imu, gnss, rvs


# --- what the flight controller sends --------------------------------------------------
def test_mavlink_streams_rates_units_and_timestamps():
    speedup = 10.0               # x20 does not keep its pace on a loaded 2-core machine
    scn = short_scenario()

    async def main():
        peer = await Peer.open()
        emu = Emulator(config(scn, peer.port, speedup=speedup))
        report = await emu.run()
        peer.close()
        return emu, peer, report

    emu, peer, report = run(main())
    sim, imu, gnss, rvs = expected_samples(scn, 3)
    t_end = emu.t_end_s
    assert t_end == pytest.approx(33.0)
    fc0 = report["clocks"]["fc_at_flight_start_s"]

    # HIGHRES_IMU: every sample, SI, FRD mean rates over the 10 ms interval, device time stamps
    hi = peer.of_type("HIGHRES_IMU")
    assert len(hi) == len(imu) == round(t_end * 100)
    steps = np.diff([m.time_usec for _, m in hi])
    assert (steps == 10_000).all()
    for (_, m), s in zip(hi[::97], imu[::97]):
        assert m.time_usec == round((fc0 + s.t_device_s) * 1e6)
        np.testing.assert_allclose([m.xgyro, m.ygyro, m.zgyro], np.array(s.dtheta_b_rad) / s.dt_s, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose([m.xacc, m.yacc, m.zacc], np.array(s.dv_b_mps) / s.dt_s, rtol=1e-6, atol=1e-6)
        assert m.fields_updated & 0x3F == 0x3F
    # on the ground the accelerometers read -g on the down axis, FRD
    assert hi[50][1].zacc == pytest.approx(-9.8, abs=0.05)

    # the device clock advances `speedup` times faster than the receive clock
    t_rx = np.array([t for t, _ in hi])
    t_dev = np.array([m.time_usec for _, m in hi]) * 1e-6
    slope = np.polyfit(t_rx, t_dev, 1)[0]               # the achieved speedup
    assert slope == pytest.approx(speedup, rel=0.05)
    jitter_wall = t_rx - (t_rx[0] + (t_dev - t_dev[0]) / speedup)
    jitter_wall = np.abs(jitter_wall - np.median(jitter_wall))
    # on time but for the stalls of a loaded machine (exact pacing: the injected-clock test)
    assert np.median(jitter_wall) < 0.005 and np.percentile(jitter_wall, 90) < 0.2

    # rates the emulator reports, device time and wall time
    sent = report["sent"]
    assert sent["HIGHRES_IMU"]["rate_device_hz"] == pytest.approx(100.0, rel=1e-3)
    # wall rates from the first and last send only (the pace itself: the slope above): a
    # stall of up to the 0.2 s allowed above at either end moves them by that over the
    # flight's wall duration
    stall_rel = 2 * 0.2 / (t_end / speedup)
    assert sent["HIGHRES_IMU"]["rate_wall_hz"] == pytest.approx(100.0 * speedup, rel=stall_rel)
    for name, hz in (("DISTANCE_SENSOR", 10.0), ("OPTICAL_FLOW", 10.0), ("GPS_INPUT", 1.0)):
        assert sent[name]["rate_device_hz"] == pytest.approx(hz, rel=1e-3)
        assert sent[name]["rate_wall_hz"] == pytest.approx(hz * speedup, rel=stall_rel if hz > 1 else 0.25)

    # HEARTBEAT and SYSTEM_TIME at 1 Hz of the device clock; the flight controller's identity
    hb = [m for _, m in peer.of_type("HEARTBEAT")]
    assert {(m.get_srcSystem(), m.get_srcComponent(), m.type, m.autopilot) for m in hb} == {
        (1, 1, mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)}
    assert 0.8 * t_end <= len(hb) <= t_end + 0.2 * speedup + 3   # the flight plus the 0.2 s linger
    st = [m for _, m in peer.of_type("SYSTEM_TIME")]
    boot_ms = np.array([m.time_boot_ms for m in st])
    # the clock as read at sending; a stall longer than an interval (50 ms wall at x20)
    # skips a tick rather than bursting stale ones, so a loaded machine stretches it
    spacing_ms = np.polyfit(np.arange(len(st)), boot_ms, 1)[0]
    assert 995.0 < spacing_ms < 1250.0

    # GPS_INPUT: 1 Hz; a fix on the ground, none from the start of motion to GNSS-on and
    # after the loss; GPS week time and SYSTEM_TIME's Unix time on one time scale with the
    # device clock
    gps = [m for _, m in peer.of_type("GPS_INPUT")]
    assert len(gps) == round(t_end)
    t_valid = np.array([m.time_usec for m in gps]) * 1e-6 - fc0
    fix = np.array([m.fix_type for m in gps])
    on = (t_valid < HOLD_S - 1e-3) | (t_valid > HOLD_S + 5.0 - 1e-3) & (t_valid < HOLD_S + 20.0 - 1e-3)
    assert (fix[on] == 3).all() and (fix[~on] == mavlink.GPS_FIX_TYPE_NO_FIX).all()
    gps_s = np.array([m.time_week * WEEK_S + m.time_week_ms * 1e-3 for m in gps])
    assert np.ptp(gps_s - np.array([m.time_usec for m in gps]) * 1e-6) < 1.5e-3
    unix_minus_boot = np.array([m.time_unix_usec * 1e-6 - m.time_boot_ms * 1e-3 for m in st])
    assert np.ptp(unix_minus_boot) < 2e-3
    offset_gps = gps_s[0] - gps[0].time_usec * 1e-6
    assert unix_minus_boot[0] == pytest.approx(GPS_EPOCH_UNIX_S + offset_gps - GPS_MINUS_UTC_S, abs=2e-3)
    good = [m for m in gps if m.fix_type == 3]
    assert len(good) == len(gnss) == 2 + 15
    for m, f in zip(good, gnss):
        assert m.lat == round(math.degrees(f.lat_rad) * 1e7) and m.lon == round(math.degrees(f.lon_rad) * 1e7)
        assert m.alt == pytest.approx(f.h_m, abs=1e-3)
        np.testing.assert_allclose([m.vn, m.ve, m.vd], f.v_ned_mps, atol=1e-5)
        assert m.time_usec == round((fc0 + f.t_device_s) * 1e6)

    # DISTANCE_SENSOR (down, cm) and OPTICAL_FLOW (Vx forward, Vz right, m; quality) at 10 Hz
    ds = [m for _, m in peer.of_type("DISTANCE_SENSOR")]
    of = [m for _, m in peer.of_type("OPTICAL_FLOW")]
    assert len(ds) == len(of) == len(rvs) == round(t_end * 10)
    for d, o, (alt, vel) in zip(ds[::7], of[::7], rvs[::7]):
        assert d.orientation == mavlink.MAV_SENSOR_ROTATION_PITCH_270 == 25
        assert d.current_distance == round(alt.height_m * 100)
        assert o.ground_distance == pytest.approx(alt.height_m, abs=1e-4)
        assert o.flow_comp_m_x == pytest.approx(vel.vx_a_mps, abs=1e-5)
        assert o.flow_comp_m_y == pytest.approx(vel.vz_a_mps, abs=1e-5)
        assert o.quality == 255 and d.time_boot_ms == round((fc0 + alt.t_device_s) * 1e3)
    moving = of[-1]
    truth = sim.traj.state_at([t_end - 0.4])
    assert moving.flow_comp_m_x == pytest.approx(np.linalg.norm(truth.v_n_mps[0, :2]), abs=1.5)

    # our own MAVLink codec takes every one of them: only the no-fix epochs are refused
    codec = MavlinkCodec("fc")
    samples = []
    for t, data in peer.rx:
        samples += codec.feed(data, t)
    kinds = {k: sum(isinstance(s, k) for s in samples) for k in (ImuSample, GnssFix, RadarAltitude, DopplerVelocity)}
    assert kinds == {ImuSample: len(imu), GnssFix: 17, RadarAltitude: 2 * len(rvs), DopplerVelocity: len(rvs)}
    assert codec.counters.get("fc/GPS_INPUT:0", Reason.FIX_TOO_LOW) == round(t_end) - 17
    rejected = {src: {k: n for k, n in c.items() if k != "accepted"} for src, c in codec.counters.as_dict().items()}
    assert {src: c for src, c in rejected.items() if c} == {"fc/GPS_INPUT:0": {"fix_too_low": round(t_end) - 17},
                                                             "fc": {"ignored": len(hb) + len(st)}}


def test_fc_side_of_stream_requests_and_timesync():
    """SET_MESSAGE_INTERVAL answered with COMMAND_ACK and honoured (decimation by whole
    samples, never faster than the device), -1 disables, 0 restores, unknown messages are
    UNSUPPORTED; GET_MESSAGE_INTERVAL; TIMESYNC answered with the device clock."""
    scn = short_scenario(duration_s=14.0)
    K = 10.0

    async def main():
        peer = await Peer.open()
        emu = Emulator(config(scn, peer.port, speedup=K, wait_peer_s=5.0, ground_hold_s=1.0))
        task = asyncio.create_task(emu.run())
        async with asyncio.timeout(10):
            while peer.addr is None:
                await asyncio.sleep(0.01)
        G = mavlink

        def cmd(command, p1=0.0, p2=0.0):
            peer.send(peer.mav.command_long_encode(1, 1, command, 0, p1, p2, 0, 0, 0, 0, 0))

        cmd(G.MAV_CMD_SET_MESSAGE_INTERVAL, G.MAVLINK_MSG_ID_HIGHRES_IMU, 20_000)     # 50 Hz
        cmd(G.MAV_CMD_SET_MESSAGE_INTERVAL, G.MAVLINK_MSG_ID_DISTANCE_SENSOR, -1)     # off
        cmd(G.MAV_CMD_SET_MESSAGE_INTERVAL, G.MAVLINK_MSG_ID_GPS_RAW_INT, 1_000_000)  # on, 1 Hz
        cmd(G.MAV_CMD_SET_MESSAGE_INTERVAL, G.MAVLINK_MSG_ID_OPTICAL_FLOW, 1_000)     # 1 kHz: capped at 10 Hz
        cmd(G.MAV_CMD_SET_MESSAGE_INTERVAL, G.MAVLINK_MSG_ID_VFR_HUD, 100_000)        # not produced
        cmd(G.MAV_CMD_GET_MESSAGE_INTERVAL, G.MAVLINK_MSG_ID_HIGHRES_IMU)
        peer.send(peer.mav.timesync_encode(0, 123_456_789))
        peer.send(peer.mav.heartbeat_encode(G.MAV_TYPE_ONBOARD_CONTROLLER, G.MAV_AUTOPILOT_INVALID, 0, 0, 4))
        report = await task
        peer.close()
        return emu, peer, report

    emu, peer, report = run(main())
    G = mavlink
    acks = {m.command: [] for _, m in peer.of_type("COMMAND_ACK")}
    for _, m in peer.of_type("COMMAND_ACK"):
        acks[m.command].append(m.result)
        assert (m.target_system, m.target_component) == (1, 191)
    assert acks[G.MAV_CMD_SET_MESSAGE_INTERVAL] == [G.MAV_RESULT_ACCEPTED] * 4 + [G.MAV_RESULT_UNSUPPORTED]
    assert acks[G.MAV_CMD_GET_MESSAGE_INTERVAL] == [G.MAV_RESULT_ACCEPTED]
    (mi,) = [m for _, m in peer.of_type("MESSAGE_INTERVAL")]
    assert (mi.message_id, mi.interval_us) == (G.MAVLINK_MSG_ID_HIGHRES_IMU, 20_000)

    # the requests were in before the flight started: the whole flight honours them
    fc0 = report["clocks"]["fc_at_flight_start_s"]
    hi = [m for _, m in peer.of_type("HIGHRES_IMU")]
    assert len(hi) == round(emu.t_end_s * 50)
    assert (np.diff([m.time_usec for m in hi]) == 20_000).all()
    # a 20 ms message carries the mean of its two 10 ms increments
    _, imu, _, rvs = expected_samples(scn, 3, hold_s=1.0)
    for j in (3, 100, len(hi) - 1):
        a, b = imu[2 * j], imu[2 * j + 1]
        mean_w = (np.array(a.dtheta_b_rad) + b.dtheta_b_rad) / (a.dt_s + b.dt_s)
        assert hi[j].time_usec == round((fc0 + b.t_device_s) * 1e6)
        np.testing.assert_allclose([hi[j].xgyro, hi[j].ygyro, hi[j].zgyro], mean_w, rtol=1e-6, atol=1e-9)
    assert peer.of_type("DISTANCE_SENSOR") == []
    assert len(peer.of_type("OPTICAL_FLOW")) == len(rvs)                 # capped at the device's 10 Hz
    raw = [m for _, m in peer.of_type("GPS_RAW_INT")]
    assert len(raw) == round(emu.t_end_s)
    good = [m for m in raw if m.fix_type == 3]
    assert good and all(m.vel > 0 and 0 <= m.cog < 36000 for m in good[-3:])

    # TIMESYNC: tc1 is the device clock (ns) at the answer, ts1 echoed
    (ts,) = [m for _, m in peer.of_type("TIMESYNC")]
    assert ts.ts1 == 123_456_789
    assert report["clocks"]["fc_boot_s"] <= ts.tc1 * 1e-9 <= fc0 + 1.0

    # the report records the conversation
    reqs = report["stream_requests"]
    assert [(r["message"], r["result"]) for r in reqs] == [
        ("HIGHRES_IMU", "MAV_RESULT_ACCEPTED"), ("DISTANCE_SENSOR", "MAV_RESULT_ACCEPTED"),
        ("GPS_RAW_INT", "MAV_RESULT_ACCEPTED"), ("OPTICAL_FLOW", "MAV_RESULT_ACCEPTED"),
        ("VFR_HUD", "MAV_RESULT_UNSUPPORTED")]
    assert reqs[0]["achieved_hz"] == pytest.approx(50.0) and reqs[1]["achieved_hz"] is None
    assert reqs[3]["requested_hz"] == pytest.approx(1000.0) and reqs[3]["achieved_hz"] == pytest.approx(10.0)
    assert report["streams"]["HIGHRES_IMU"]["achieved_hz"] == pytest.approx(50.0)
    assert report["timesync"]["requests_answered"] == 1 and report["peer_seen"]


def test_serial_frames_devices_with_their_own_clocks():
    scn = short_scenario(duration_s=12.0, gnss_on_s=2.0, gnss_lost_s=10.0)
    K = 20.0

    async def main():
        loop = asyncio.get_running_loop()
        peer = await Peer.open()
        sinks = {}
        for name in ("imu", "rvs", "gnss"):
            sinks[name] = await bind(FramesSink)
        cfg = config(scn, peer.port, speedup=K, protocol="serial-frames", ground_hold_s=1.0,
                     **{f"{n}_url": f"udpout:127.0.0.1:{s.port}" for n, s in sinks.items()})
        emu = Emulator(cfg)
        task = asyncio.create_task(emu.run())
        async with asyncio.timeout(10):
            while peer.addr is None:
                await asyncio.sleep(0.01)
        peer.send(peer.mav.command_long_encode(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                               mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, 10_000, 0, 0, 0, 0, 0))
        report = await task
        peer.close()
        return emu, peer, sinks, report

    emu, peer, sinks, report = run(main())
    t_end = emu.t_end_s
    fc0 = report["clocks"]["fc_at_flight_start_s"]
    kns = KnsFrameCodec("imu")
    imu = [s for t, d in sinks["imu"].rx for s in kns.feed(d, t)]
    assert len(imu) == round(t_end * 100) and kns.counters.as_dict() == {"imu/KNS_IMU": {"accepted": len(imu)}}
    assert all(s.dt_s == pytest.approx(0.01) and s.dtheta_b_rad is not None for s in imu)
    # the IMU's own clock: the flight controller's plus 5 s
    assert imu[0].t_device_s == pytest.approx(fc0 + 0.01 + 5.0, abs=1e-6)
    rvs_codec = KnsFrameCodec("rvs")
    rvs = [s for t, d in sinks["rvs"].rx for s in rvs_codec.feed(d, t)]
    heights = [s for s in rvs if isinstance(s, RadarAltitude)]
    assert len(heights) == round(t_end * 10) and all(s.valid for s in heights)
    assert heights[0].t_device_s == pytest.approx(fc0 + 0.1 + 12.0, abs=1e-6)
    ubx = UbxCodec("gnss")
    fixes = [s for t, d in sinks["gnss"].rx for s in ubx.feed(d, t)]
    assert len(fixes) == 8                                 # 2 to 10 s of motion (the 1 s hold has no epoch)
    assert ubx.counters.get("gnss/NAV-PVT", Reason.FIX_TOO_LOW) == round(t_end) - 8
    tow = np.array([f.t_valid_s for f in fixes])
    assert np.allclose(np.diff(tow), 1.0)
    # the wall-clock rate of the IMU frames is K x 100 Hz
    t_rx = np.array([t for t, _ in sinks["imu"].rx])
    assert (len(t_rx) - 1) / (t_rx[-1] - t_rx[0]) == pytest.approx(100.0 * K, rel=0.05)
    # the flight-controller link carries only the FC's own messages; no MAVLink sensors to request
    names = {m.get_type() for _, m in peer.decoded}
    assert {"HEARTBEAT", "SYSTEM_TIME"} <= names and not names & {"HIGHRES_IMU", "GPS_INPUT", "OPTICAL_FLOW"}
    (ack,) = [m for _, m in peer.of_type("COMMAND_ACK")]
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED


# --- pacing against an injected clock ------------------------------------------------------
class VirtualTime:
    """A virtual monotonic clock: ``sleep`` registers a wake-up time; ``drive`` advances the
    clock to the earliest one, one at a time, letting real I/O run in between."""

    def __init__(self, t0: float = 100.0):
        self.t = t0
        self._sleepers: list[tuple[float, int, asyncio.Future]] = []
        self._n = 0
        self.busy = 0              # work in progress outside the loop: time stands still

    def now(self) -> float:
        return self.t

    async def sleep(self, dt: float) -> None:
        fut = asyncio.get_running_loop().create_future()
        self._n += 1
        heapq.heappush(self._sleepers, (self.t + max(dt, 0.0), self._n, fut))
        await fut

    async def drive(self) -> None:
        while True:
            await asyncio.sleep(0)
            await asyncio.sleep(0)
            if self.busy:
                await asyncio.sleep(0.001)
            elif self._sleepers:
                t, _, fut = heapq.heappop(self._sleepers)
                self.t = max(self.t, t)
                if not fut.done():
                    fut.set_result(None)


def test_pacing_against_an_injected_clock():
    """Every sample goes out when the injected clock reaches its time stamp divided by the
    speedup: never early, and (with generation one batch ahead) on time."""
    scn = short_scenario(duration_s=6.0)
    K = 10.0

    vt = VirtualTime()

    class Recording(Emulator):
        def _send(self, name, data, dev_s, link=None):
            log.append((self._clock(), name, dev_s))
            super()._send(name, data, dev_s, link)

        def _take_batch(self):          # sample generation (worker thread) takes no virtual time
            vt.busy += 1
            try:
                return super()._take_batch()
            finally:
                vt.busy -= 1

    log: list = []

    async def main():
        peer = await Peer.open()
        emu = Recording(config(scn, peer.port, speedup=K, ground_hold_s=1.0, linger_s=0.0), clock=vt.now,
                        sleep=vt.sleep)
        driver = asyncio.create_task(vt.drive())
        report = await emu.run()
        driver.cancel()
        peer.close()
        return emu, report

    emu, report = run(main())
    fc0, mono0 = report["clocks"]["fc_at_flight_start_s"], emu._mono_flight0
    sensors = [(t, dev) for t, name, dev in log if name in ("HIGHRES_IMU", "GPS_INPUT", "OPTICAL_FLOW")]
    assert len(sensors) == round(emu.t_end_s * 100) + round(emu.t_end_s) + round(emu.t_end_s * 10)
    due = np.array([mono0 + (dev - fc0) / K for _, dev in sensors])
    sent = np.array([t for t, _ in sensors])
    assert (sent >= due - 1e-9).all()                            # never early
    assert np.mean(np.abs(sent - due) < 1e-9) > 0.98              # on time
    hb = np.array([dev for _, name, dev in log if name == "HEARTBEAT"])
    assert np.allclose(np.diff(hb), 1.0, atol=1e-6)               # 1 Hz of the device clock
    # virtual wall time of the flight: its simulated duration over K
    assert max(sent) - mono0 == pytest.approx(emu.t_end_s / K, abs=1e-6)


# --- the scorer against a scripted daemon with known errors --------------------------------
ERR_NED_M = np.array([3.0, -4.0, 2.0])         # position error, NED m (est - truth): 5 m horizontal, 2 m low
ERR_VEL_NED_MPS = np.array([0.0, 0.5, 0.0])
ERR_YAW_DEG = 1.0


class ScriptedDaemon:
    """Answers the emulator like a daemon whose solution is truth plus known errors: on
    every 5th HIGHRES_IMU it sends ODOMETRY and GLOBAL_POSITION_INT of that instant;
    STATUSTEXT mode changes at scripted times; a reset at a scripted time; optional
    SET_GPS_GLOBAL_ORIGIN; time stamps on the flight controller's clock or on its own
    (then with TIMESYNC requests)."""

    def __init__(self, peer: Peer, emu: Emulator, *, own_clock: bool, send_origin: bool):
        self.peer, self.emu, self.own_clock, self.send_origin = peer, emu, own_clock, send_origin
        self.k = emu.cfg.speedup
        self._offset = None
        self.n = 0
        self.modes = [(1.0, "inertial"), (4.0, "gnss"), (9.0, "rvs")]
        self.reset_at_s = 6.0
        self.origin = None
        self._last_ts = -1.0
        peer.on_message = self.on_message

    def own_time_s(self) -> float:
        return asyncio.get_running_loop().time() + 5000.0

    def own_stamp_s(self, fc_s: float) -> float:
        """The daemon's clock at the flight controller's time ``fc_s``: the device clock
        mapped by the known rate and the least-delayed arrival seen (a lower envelope)."""
        offset = self.own_time_s() - fc_s / self.k
        self._offset = offset if self._offset is None else min(self._offset, offset)
        return self._offset + fc_s / self.k

    def on_message(self, m, t_rx) -> None:
        if m.get_type() != "HIGHRES_IMU":
            return
        self.n += 1
        fc_s = m.time_usec * 1e-6
        t_s = fc_s - self.emu._fc_flight0_s
        G = mavlink
        if self.own_clock and t_rx - self._last_ts > 0.05:
            self._last_ts = t_rx
            self.peer.send(self.peer.mav.timesync_encode(0, round(self.own_time_s() * 1e9)))
        while self.modes and t_s >= self.modes[0][0]:
            _, mode = self.modes.pop(0)
            self.peer.send(self.peer.mav.statustext_encode(G.MAV_SEVERITY_INFO, f"KNS: mode -> {mode}".encode()))
        if self.n % 5:
            return
        st = self.emu.traj.state_at([t_s])
        lat, lon, h = st.lat_rad[0], st.lon_rad[0], st.h_m[0]
        r_n, r_e = earth.radii_m(lat)
        lat_e = lat + ERR_NED_M[0] / (r_n + h)
        lon_e = lon + ERR_NED_M[1] / ((r_e + h) * math.cos(lat))
        h_e = h - ERR_NED_M[2]
        if self.origin is None:
            self.origin = (lat, lon, h)
            if self.send_origin:
                self.peer.send(self.peer.mav.set_gps_global_origin_encode(
                    1, round(math.degrees(lat) * 1e7), round(math.degrees(lon) * 1e7), round(h * 1e3)))
        stamp_s = self.own_stamp_s(fc_s) if self.own_clock else fc_s
        v = st.v_n_mps[0] + ERR_VEL_NED_MPS
        xyz = earth.ned_offset_m(lat_e, lon_e, h_e, *self.origin)
        eul = st.euler_rad[0] + np.radians([0.0, 0.0, ERR_YAW_DEG])
        q = euler_to_quat(eul[None])[0]
        C_nb = euler_to_dcm(eul[None])[0]
        v_b = C_nb.T @ v
        cov = np.diag([4.0, 4.0, 9.0, 1e-4, 1e-4, 4e-4])
        if 7.0 <= t_s < 7.5:
            cov[0, 1] = cov[1, 0] = 10.0                   # not positive definite: flagged
        urt = cov[np.triu_indices(6)]
        vcov = np.diag([0.04, 0.04, 0.09, 1e-4, 1e-4, 1e-4])[np.triu_indices(6)]
        reset = 1 if t_s >= self.reset_at_s else 0
        w = st.omega_ib_b_radps[0]
        self.peer.send(self.peer.mav.odometry_encode(
            round(stamp_s * 1e6), G.MAV_FRAME_LOCAL_FRD, G.MAV_FRAME_BODY_FRD, *xyz, list(q), *v_b, *w,
            list(urt), list(vcov), reset, G.MAV_ESTIMATOR_TYPE_VIO, 80))
        self.peer.send(self.peer.mav.global_position_int_encode(
            round(stamp_s * 1e3), round(math.degrees(lat_e) * 1e7), round(math.degrees(lon_e) * 1e7), round(h_e * 1e3),
            0, *[round(x * 100) for x in v], round(math.degrees(eul[2]) % 360 * 100)))


@pytest.mark.parametrize("own_clock,send_origin", [(False, True), (True, False)])
def test_scorer_against_a_scripted_daemon(own_clock, send_origin, tmp_path):
    """The scripted daemon shares the emulator's event loop, so a loaded machine delays
    its answers: a moderate speedup keeps that delay small in device time."""
    scn = short_scenario(duration_s=12.0)
    K = 4.0

    async def main():
        peer = await Peer.open()
        emu = Emulator(config(scn, peer.port, speedup=K, ground_hold_s=1.0, wait_peer_s=5.0))
        ScriptedDaemon(peer, emu, own_clock=own_clock, send_origin=send_origin)
        task = asyncio.create_task(emu.run())
        async with asyncio.timeout(10):
            while peer.addr is None:
                await asyncio.sleep(0.01)
        peer.send(peer.mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                            0, 0, 4))
        report = await task
        peer.close()
        return emu, report

    emu, report = run(main())
    js, png = emu.write_report(tmp_path, report)
    assert js.exists() and png.stat().st_size > 10_000
    tb = report["time_base"]
    if own_clock:
        assert tb["odometry"]["timesync"] > 0.9 * sum(tb["odometry"].values())
        assert report["clock_map"]["slope_fc_per_peer"] == pytest.approx(K, rel=0.02)
        assert report["origin"]["source"] == "inferred from GLOBAL_POSITION_INT"
    else:
        assert tb["odometry"]["fc"] == sum(tb["odometry"].values()) > 100
        assert report["origin"]["source"] == "SET_GPS_GLOBAL_ORIGIN"
    # the scripted errors come back
    # on its own clock, the daemon's time stamps and the scorer's clock map both rest on
    # lower envelopes of arrival delays: their jitter x K x 45 m/s is left
    tol, tol_max = (0.05, 0.05) if not own_clock else (0.4, 1.5)
    for src in ("global_position_int", "odometry"):
        g = report["scores"][src]["all"]
        assert g["pos_h_m"]["rms"] == pytest.approx(5.0, abs=tol), src
        assert g["pos_v_m"]["rms"] == pytest.approx(2.0, abs=tol) and g["pos_v_m"]["final"] == pytest.approx(-2.0, abs=tol)
        assert g["vel_mps"]["rms"] == pytest.approx(0.5, abs=0.02 + tol / 10), src
        assert g["yaw_deg"]["final"] == pytest.approx(ERR_YAW_DEG, abs=0.02), src
        pm = g["pos_max_paper_m"]                  # x = N, y = Up, z = E
        assert (pm["x"], pm["y"], pm["z"]) == pytest.approx((3.0, -2.0, -4.0), abs=tol_max)
    odo = report["scores"]["odometry"]["all"]
    assert odo["att_deg"]["rms"] == pytest.approx(ERR_YAW_DEG, abs=0.02)
    assert odo["rate_dps"]["max"] < 0.01
    # NEES of the known errors against the reported covariance: (9 + 16) / 4 + 4 / 9 = 6.69
    assert odo["nees_pos_mean"] == pytest.approx(6.69, rel=0.03)
    assert odo["nees_vel_mean"] == pytest.approx(0.25 / 0.04, rel=0.1)
    ck = report["checks"]["odometry"]
    assert ck["frame_id"] == {str(mavlink.MAV_FRAME_LOCAL_FRD): report["received"]["ODOMETRY"]}
    assert ck["estimator_type"] == {str(mavlink.MAV_ESTIMATOR_TYPE_VIO): report["received"]["ODOMETRY"]}
    assert ck["quality_min"] == ck["quality_max"] == 80
    assert 3 <= ck["pose_cov_not_pd"] <= 12 and ck["vel_cov_not_pd"] == 0
    assert [(c["from"], c["to"]) for c in ck["reset_counter_changes"]] == [(0, 1)]
    assert ck["reset_counter_changes"][0]["t_s"] == pytest.approx(6.0, abs=0.1 + 0.5 * own_clock)
    # GLOBAL_POSITION_INT's time_boot_ms on the daemon's clock: 1 ms is K ms of flight (0.45 m)
    assert ck["odometry_vs_global_m"] < (0.1 if not own_clock else 0.6)
    # the mode timeline from STATUSTEXT (at its arrival: up to 1 s wall late on a loaded machine)
    assert [m["mode"] for m in report["modes"]] == ["inertial", "gnss", "rvs"]
    for m, t_scripted in zip(report["modes"], (1.0, 4.0, 9.0)):
        assert t_scripted <= m["t_s"] <= t_scripted + 1.0 * K
    assert [m["t_s"] for m in report["modes"]] == sorted(m["t_s"] for m in report["modes"])
    assert set(report["scores"]["odometry"]["by_mode"]) == {"unknown", "inertial", "gnss", "rvs"}


def test_scoring_helpers():
    assert mode_from_text("KNS: mode gnss -> rvs (GNSS absent > 3 s)") == "rvs"
    assert mode_from_text("KNS mode: inertial") == "inertial"
    assert mode_from_text("KNS align->inertial: aligned (levelled)") == "inertial"
    assert mode_from_text("KNS source fc/GPS_INPUT:0 lost") is None
    assert mode_from_text("GNSS lost") is None
    assert mode_from_text("KNS: accel fault") is None
    m = from_upper_triangle(np.arange(21.0))
    assert (m == m.T).all() and m[0, 5] == 5.0 and m[1, 1] == 6.0 and m[5, 5] == 20.0
    cm = ClockMap(slope_prior=10.0)
    cm.add(1.0, 100.0)
    assert cm.to_fc(1.5) == pytest.approx(105.0)                  # the prior slope with one pair
    cm = ClockMap(slope_prior=10.0)
    for k in range(10):
        cm.add(2.0 + k * 0.1, 200.0 + k * 0.2)                    # a device clock twice as fast
    assert cm.slope == pytest.approx(2.0) and cm.to_fc(3.0) == pytest.approx(202.0)


def test_kns_emulate_command(tmp_path, capsys):
    from kns_service.cli import main
    rc = main(["emulate", "--scenario", "paper-rvs", "--speedup", "20", "--duration", "8", "--ground-hold", "2",
               "--target", "udpout:127.0.0.1:9", "--bind", "127.0.0.1:0", "--wait-peer", "0", "--linger", "0",
               "--quiet", "--out", str(tmp_path)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "report:" in out and (tmp_path / "report.json").exists() and (tmp_path / "errors.png").exists()


def test_kns_demo_refuses_a_missing_configuration(tmp_path, capsys):
    """A configuration file that is not there is bad input: refused while parsing, in one
    line naming it, exit 2 (exit 3 is for a daemon that is not there)."""
    from kns_service.cli import main
    rc = main(["demo", "--config", str(tmp_path / "missing.toml"), "--out", str(tmp_path)])
    assert rc == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert "--config" in line and "missing.toml: no such file" in line


def test_status_line_rewrites_itself_on_a_terminal():
    import io

    from kns_service.commands.emulate import StatusPrinter
    from sim_link.emulator import EmulatorStatus

    class Tty(io.StringIO):
        def isatty(self):
            return True

    st = EmulatorStatus(phase="flying", t_s=70.0, t_motion_s=10.0, t_end_s=1260.0, motion_start_s=60.0,
                        speedup=10.0, mode="gnss",
                        live={"odometry": {"pos_h_m": 1.5, "pos_v_m": -0.5, "vel_mps": 0.02, "att_deg": 0.01,
                                           "quality": 97}},
                        sent_hz={"imu": 100.0, "gnss": 1.0, "rvs": 10.0}, received_hz={"ODOMETRY": 50.0},
                        late_max_s=0.0, peer=True)
    tty = Tty()
    p = StatusPrinter(tty)
    p(st)
    p(st)
    p.finish()
    text = tty.getvalue()
    assert text.count("\r") == 2 and text.endswith("\n") and "mode gnss" in text and "IMU 100" in text
    assert "t +10/1200 s" in text
    pipe = io.StringIO()
    p = StatusPrinter(pipe, every_s=5.0, clock=iter([0.0, 1.0, 6.0]).__next__)
    for _ in range(3):
        p(st)
    assert pipe.getvalue().count("\n") == 2 and "\r" not in pipe.getvalue()
