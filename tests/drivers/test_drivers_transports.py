"""Transports end to end: UDP and TCP on loopback, serial through cross-connected pseudo-terminals."""

from __future__ import annotations

import asyncio
import os
import tty

import pytest
import serial

from drivers.codecs.kns_frames import KnsFrameCodec, pack_imu_frame
from drivers.codecs.mavlink import MavlinkCodec, MavlinkEncoder
from drivers.counters import Reason
from drivers.samples import ImuSample
from drivers.transports import Backoff, SerialTransport, TcpTransport, TransportClosed, UdpTransport, transport_for_url

FAST = Backoff(initial_s=0.02, max_s=0.2, factor=2.0)


def run(coro, timeout_s: float = 10.0):
    """Run ``coro`` on a fresh loop, failing after ``timeout_s``."""
    return asyncio.run(asyncio.wait_for(coro, timeout_s))


def imu_frame(counter: int) -> bytes:
    return pack_imu_frame(
        counter=counter,
        t_device_us=10_000 * (counter + 1),
        dtheta_b_rad=(1e-4 * counter, 0.0, 0.0),
        dv_b_mps=(0.0, 0.0, -0.0980665),
        interval_us=10_000,
    )


async def until(predicate, timeout_s: float = 5.0) -> None:
    """Poll ``predicate`` every 10 ms until it holds."""
    async with asyncio.timeout(timeout_s):
        while not predicate():
            await asyncio.sleep(0.01)


async def collect(transport, codec, n: int) -> list:
    """Receive and decode until ``n`` samples arrived."""
    out: list = []
    while len(out) < n:
        data, t_rx = await transport.recv()
        out += codec.feed(data, t_rx)
    return out


def test_url_selects_transport():
    assert isinstance(transport_for_url("udp:127.0.0.1:14550"), UdpTransport)
    assert isinstance(transport_for_url("udpout:127.0.0.1:14550"), UdpTransport)
    assert isinstance(transport_for_url("tcp:localhost:5760"), TcpTransport)
    assert isinstance(transport_for_url("serial:/dev/ttyUSB0:921600"), SerialTransport)
    for bad in ("udp:127.0.0.1", "ftp:host:1", "serial:/dev/ttyS0:fast", "tcp::5760", "nonsense"):
        with pytest.raises(ValueError):
            transport_for_url(bad)


def test_udp_listen_and_udpout_exchange_with_injected_clock():
    async def body():
        listener = transport_for_url("udp:127.0.0.1:0", clock=lambda: 42.0)
        assert listener.socket is None                         # before open
        await listener.open()
        port = listener.local_address[1]
        assert listener.socket.getsockname() == ("127.0.0.1", port)
        sender = transport_for_url(f"udpout:127.0.0.1:{port}", clock=lambda: 7.0)
        await sender.open()
        enc = MavlinkEncoder(1, 1)
        imu = ImuSample(t_device_s=1.0, t_rx_s=0.0, source="emu", omega_b_radps=(0.1, 0.2, 0.3), f_b_mps2=(0, 0, -9.8))
        for _ in range(5):
            sender.send(enc.encode(imu))
        codec = MavlinkCodec("fc")
        samples = await collect(listener, codec, 5)
        assert all(s.t_rx_s == 42.0 and s.source == "fc/HIGHRES_IMU:0" for s in samples)
        listener.send(b"before")  # nobody accepted yet: not sent
        assert listener.stats.tx_no_peer == 6 and listener.peer is None
        listener.accept_peer(sender.local_address)  # the owner accepted the sender's frames
        listener.send(b"reply")
        assert await sender.recv() == (b"reply", 7.0)
        assert listener.stats.peer_changes == 1
        assert listener.stats.rx_chunks == 5 and sender.stats.tx_bytes > 0
        await sender.close()
        await listener.close()
        with pytest.raises(TransportClosed):
            await listener.recv()

    run(body())


def test_udp_listener_without_peer_drops_and_counts_send():
    async def body():
        listener = transport_for_url("udp:127.0.0.1:0")
        await listener.open()
        listener.send(b"nobody")
        assert listener.stats.tx_no_peer == 6 and listener.stats.tx_dropped == 0
        await listener.close()

    run(body())


def test_tcp_client_survives_device_power_cycle():
    async def body():
        received: list[bytes] = []

        async def device_session(reader, writer, frames):
            writer.write(b"".join(frames))
            await writer.drain()
            received.append(await reader.read(100))
            writer.close()

        async def first(reader, writer):
            await device_session(reader, writer, [imu_frame(i) for i in range(3)])

        server = await asyncio.start_server(first, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        client = transport_for_url(f"tcp:127.0.0.1:{port}", backoff=FAST)
        await client.open()
        await client.wait_connected()
        client.send(b"hello")
        codec = KnsFrameCodec("imu")
        assert len(await collect(client, codec, 3)) == 3
        server.close()
        await server.wait_closed()
        await until(lambda: not client.stats.connected)
        await asyncio.sleep(0.1)  # device off: connection attempts fail and back off

        async def second(reader, writer):
            await device_session(reader, writer, [imu_frame(i) for i in range(5, 8)])

        server = await asyncio.start_server(second, "127.0.0.1", port)
        await client.wait_connected()
        client.send(b"again")
        samples = await collect(client, codec, 3)
        assert [s.dtheta_b_rad[0] for s in samples] == pytest.approx([5e-4, 6e-4, 7e-4])
        assert client.stats.reconnects == 1 and client.stats.errors >= 1
        assert codec.counters.get("imu/KNS_IMU", Reason.LOST_FRAMES) == 2
        await until(lambda: len(received) == 2)
        assert received == [b"hello", b"again"]
        await client.close()
        server.close()
        await server.wait_closed()

    run(body())


def test_tcp_client_drops_a_silent_half_open_connection_and_reconnects():
    async def body():
        sessions: list[asyncio.StreamWriter] = []

        async def device(reader, writer):
            sessions.append(writer)
            writer.write(imu_frame(len(sessions)))  # then silence, the connection left open
            await writer.drain()

        server = await asyncio.start_server(device, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        client = transport_for_url(f"tcp:127.0.0.1:{port}", backoff=FAST, tcp_idle_timeout_s=0.3)
        await client.open()
        codec = KnsFrameCodec("imu")
        samples = await collect(client, codec, 2)
        assert [round(s.dtheta_b_rad[0] * 1e4) for s in samples] == [1, 2]
        assert client.stats.reconnects >= 1
        await client.close()
        for w in sessions:
            w.close()
        server.close()
        await server.wait_closed()

    run(body())


class NullModem:
    """Two pseudo-terminals cross-connected like a null-modem cable (what socat does).

    The device end is a pyserial port on one slave; the driver end is reached through a
    symlink that always names the current other slave. ``unplug`` closes that pty,
    ``replug`` opens a new one and re-points the symlink.
    """

    def __init__(self, link_path: str) -> None:
        self.link_path = link_path
        self._loop = asyncio.get_running_loop()
        self._a_master, self._a_slave = self._pty()
        self.device = serial.Serial(os.ttyname(self._a_slave), 115200, timeout=0)
        self._b: tuple[int, int] | None = None
        self._loop.add_reader(self._a_master, self._pump_a_to_b)
        self.replug()

    @staticmethod
    def _pty() -> tuple[int, int]:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        return master, slave

    def _pump_a_to_b(self) -> None:
        data = os.read(self._a_master, 65536)
        if self._b is not None:
            os.write(self._b[0], data)

    def _pump_b_to_a(self) -> None:
        try:
            data = os.read(self._b[0], 65536)
        except OSError:
            return
        os.write(self._a_master, data)

    def replug(self) -> None:
        self._b = self._pty()
        tmp = self.link_path + ".new"
        os.symlink(os.ttyname(self._b[1]), tmp)
        os.replace(tmp, self.link_path)
        self._loop.add_reader(self._b[0], self._pump_b_to_a)

    def unplug(self) -> None:
        master, slave = self._b
        self._b = None
        self._loop.remove_reader(master)
        os.close(master)
        os.close(slave)

    def close(self) -> None:
        if self._b is not None:
            self.unplug()
        self._loop.remove_reader(self._a_master)
        self.device.close()
        os.close(self._a_master)
        os.close(self._a_slave)


def test_serial_through_pty_survives_unplug_and_replug(tmp_path):
    async def body():
        modem = NullModem(str(tmp_path / "kns-imu"))
        port = transport_for_url(f"serial:{modem.link_path}:115200", backoff=FAST)
        codec = KnsFrameCodec("imu")
        try:
            await port.open()
            await port.wait_connected()
            modem.device.write(b"".join(imu_frame(i) for i in range(10)))
            assert len(await collect(port, codec, 10)) == 10
            port.send(b"to-device")
            got = bytearray()

            def device_received() -> bool:
                got.extend(modem.device.read(100))
                return bytes(got) == b"to-device"

            await until(device_received)

            modem.unplug()
            await until(lambda: not port.stats.connected)
            modem.device.write(b"".join(imu_frame(i) for i in range(10, 15)))  # lost on the unplugged cable
            await asyncio.sleep(0.15)  # reopen attempts fail and back off
            modem.replug()
            await port.wait_connected()
            modem.device.write(b"".join(imu_frame(i) for i in range(15, 25)))
            samples = await collect(port, codec, 10)
            assert [round(s.dtheta_b_rad[0] * 1e4) for s in samples] == list(range(15, 25))
            assert port.stats.reconnects == 1 and port.stats.errors >= 1
            assert codec.counters.get("imu/KNS_IMU", Reason.LOST_FRAMES) == 5
            assert codec.counters.get("imu/KNS_IMU", "accepted") == 20
        finally:
            await port.close()
            modem.close()

    run(body())
