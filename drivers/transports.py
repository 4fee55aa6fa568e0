"""Byte transports behind one asyncio interface, chosen by URL.

- ``udp:HOST:PORT``     bind and listen; ``send`` replies to the last sender.
- ``udpout:HOST:PORT``  send to HOST:PORT; its replies are received.
- ``tcp:HOST:PORT``     client; reconnects with exponential backoff when the peer closes,
                        errors, or stays silent longer than ``idle_timeout_s``.
- ``serial:PATH:BAUD``  pyserial port on a non-blocking fd watched by the event loop;
                        reopens PATH with exponential backoff after the device goes away.

Every received chunk is stamped with the injected monotonic clock at arrival.
"""

from __future__ import annotations

import asyncio
import logging
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import serial

log = logging.getLogger(__name__)

Clock = Callable[[], float]
READ_SIZE = 65536  # bytes asked of one TCP or serial read
TCP_IDLE_TIMEOUT_S = 5.0  # default: a TCP connection silent this long is taken as lost


class TransportClosed(ConnectionError):
    """``recv`` on a closed transport."""


@dataclass(frozen=True, slots=True)
class Backoff:
    """Reconnect delays, s: ``initial_s``, times ``factor`` after each failure, at most ``max_s``."""

    initial_s: float = 0.1
    max_s: float = 5.0
    factor: float = 2.0


@dataclass(slots=True)
class TransportStats:
    """Counters of one transport; ``rx_dropped`` counts chunks lost to a full receive queue,
    ``tx_dropped`` bytes not sent (not connected, or send buffer full)."""

    rx_bytes: int = 0
    rx_chunks: int = 0
    rx_dropped: int = 0
    tx_bytes: int = 0
    tx_dropped: int = 0
    errors: int = 0
    reconnects: int = 0
    connected: bool = False

    def as_dict(self) -> dict[str, int | bool]:
        """Plain copy for the health report."""
        return asdict(self)


class Transport:
    """Common part: a bounded queue of ``(bytes, t_rx_s)`` chunks filled by the I/O callbacks."""

    def __init__(self, url: str, *, clock: Clock = time.monotonic, queue_size: int = 4096) -> None:
        self.url = url
        self.stats = TransportStats()
        self._clock = clock
        self._rx: asyncio.Queue[tuple[bytes, float] | None] = asyncio.Queue(queue_size)
        self._up = asyncio.Event()
        self._closed = False

    async def open(self) -> None:
        """Start the transport (stream transports connect in the background)."""
        raise NotImplementedError

    def send(self, data: bytes) -> None:
        """Queue ``data`` for sending without blocking; dropped and counted when it cannot be sent."""
        raise NotImplementedError

    async def close(self) -> None:
        """Stop; a pending or later ``recv`` raises TransportClosed."""
        self._closed = True
        self._set_connected(False)
        self._put(None)

    async def recv(self) -> tuple[bytes, float]:
        """Next received chunk and its receive time (clock s)."""
        if self._closed and self._rx.empty():
            raise TransportClosed(self.url)
        item = await self._rx.get()
        if item is None:
            self._put(None)
            raise TransportClosed(self.url)
        return item

    async def wait_connected(self) -> None:
        """Return once the transport is connected (immediately for UDP after ``open``)."""
        await self._up.wait()

    def _set_connected(self, up: bool) -> None:
        self.stats.connected = up
        (self._up.set if up else self._up.clear)()

    def _put(self, item: tuple[bytes, float] | None) -> None:
        if self._rx.full():
            self._rx.get_nowait()
            self.stats.rx_dropped += 1
        self._rx.put_nowait(item)

    def _deliver(self, data: bytes) -> None:
        if self._closed:
            return
        self.stats.rx_bytes += len(data)
        self.stats.rx_chunks += 1
        self._put((data, self._clock()))


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self, owner: UdpTransport) -> None:
        self._owner = owner

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        self._owner._peer = addr
        self._owner._deliver(data)

    def error_received(self, exc: Exception) -> None:
        self._owner.stats.errors += 1
        log.debug("%s: %s", self._owner.url, exc)


class UdpTransport(Transport):
    """UDP: ``listen`` binds (host, port) and answers the last sender; otherwise sends to it."""

    def __init__(self, url: str, host: str, port: int, *, listen: bool, **kwargs) -> None:
        super().__init__(url, **kwargs)
        self._address = (host, port)
        self._listen = listen
        self._peer: tuple | None = None if listen else self._address
        self._transport: asyncio.DatagramTransport | None = None

    @property
    def local_address(self) -> tuple:
        """The bound (host, port), e.g. to learn an ephemeral port."""
        return self._transport.get_extra_info("sockname")

    @property
    def socket(self):
        """The open datagram socket (for socket options and kernel receive stamps), or
        None before open."""
        return None if self._transport is None else self._transport.get_extra_info("socket")

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        where = {"local_addr": self._address} if self._listen else {"remote_addr": self._address}
        self._transport, _ = await loop.create_datagram_endpoint(lambda: _Datagrams(self), **where)
        self._set_connected(True)

    def send(self, data: bytes) -> None:
        if self._transport is None or self._peer is None or self._closed:
            self.stats.tx_dropped += len(data)
            return
        self._transport.sendto(data, self._peer if self._listen else None)
        self.stats.tx_bytes += len(data)

    async def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
        await super().close()


class _Reconnecting(Transport):
    """Stream transport kept up by a background task that reopens it with backoff."""

    def __init__(self, url: str, *, backoff: Backoff = Backoff(), **kwargs) -> None:
        super().__init__(url, **kwargs)
        self._backoff = backoff
        self._task: asyncio.Task | None = None
        self._sessions = 0

    async def open(self) -> None:
        self._task = asyncio.create_task(self._run(), name=f"transport {self.url}")

    async def close(self) -> None:
        await super().close()
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass

    async def _session(self) -> None:
        """Connect, mark connected, and return when the connection is lost; OSError if it cannot connect."""
        raise NotImplementedError

    async def _run(self) -> None:
        delay = self._backoff.initial_s
        while not self._closed:
            try:
                await self._session()
            except OSError as exc:
                self.stats.errors += 1
                first = delay == self._backoff.initial_s
                log.log(logging.WARNING if first else logging.DEBUG, "%s: cannot connect: %s", self.url, exc)
                await asyncio.sleep(delay)
                delay = min(delay * self._backoff.factor, self._backoff.max_s)
                continue
            delay = self._backoff.initial_s
            log.warning("%s: connection lost; reconnecting", self.url)
            await asyncio.sleep(delay)

    def _connected(self) -> None:
        if self._sessions:
            self.stats.reconnects += 1
            log.info("%s: reconnected", self.url)
        self._sessions += 1
        self._set_connected(True)


class TcpTransport(_Reconnecting):
    """TCP client to (host, port); ``send`` is dropped while disconnected or past ``max_tx_buffer`` bytes.

    A connection silent for ``idle_timeout_s`` (None: never) is taken as lost: a device
    that lost power leaves a half-open connection that would otherwise wait forever.
    """

    max_tx_buffer = 1 << 20
    connect_timeout_s = 5.0

    def __init__(
        self, url: str, host: str, port: int, *, idle_timeout_s: float | None = TCP_IDLE_TIMEOUT_S, **kwargs
    ) -> None:
        super().__init__(url, **kwargs)
        self._address = (host, port)
        self._idle_timeout_s = idle_timeout_s
        self._writer: asyncio.StreamWriter | None = None

    async def _session(self) -> None:
        reader, writer = await asyncio.wait_for(asyncio.open_connection(*self._address), self.connect_timeout_s)
        self._writer = writer
        self._connected()
        try:
            while data := await asyncio.wait_for(reader.read(READ_SIZE), self._idle_timeout_s):
                self._deliver(data)
        except OSError as exc:  # TimeoutError included
            self.stats.errors += 1
            log.debug("%s: %s", self.url, exc)
        finally:
            self._writer = None
            self._set_connected(False)
            writer.close()

    def send(self, data: bytes) -> None:
        w = self._writer
        if w is None or w.is_closing() or w.transport.get_write_buffer_size() > self.max_tx_buffer:
            self.stats.tx_dropped += len(data)
            return
        w.write(data)
        self.stats.tx_bytes += len(data)


class SerialTransport(_Reconnecting):
    """Serial port PATH at BAUD (8N1, raw); reads and writes on the non-blocking fd from the event loop."""

    max_tx_buffer = 1 << 16

    def __init__(self, url: str, path: str, baud: int, **kwargs) -> None:
        super().__init__(url, **kwargs)
        self._path = path
        self._baud = baud
        self._fd: int | None = None
        self._tx = bytearray()
        self._lost: asyncio.Future | None = None

    async def _session(self) -> None:
        port = serial.Serial(self._path, self._baud, timeout=0, write_timeout=0)  # SerialException is an OSError
        loop = asyncio.get_running_loop()
        fd = port.fileno()
        os.set_blocking(fd, False)
        self._fd, self._lost = fd, loop.create_future()
        loop.add_reader(fd, self._readable)
        self._connected()
        try:
            await self._lost
        finally:
            loop.remove_reader(fd)
            loop.remove_writer(fd)
            self._fd = None
            self._tx.clear()
            self._set_connected(False)
            port.close()

    def _fail(self, exc: OSError | None) -> None:
        if exc is not None:
            self.stats.errors += 1
            log.debug("%s: %s", self.url, exc)
        if self._lost is not None and not self._lost.done():
            self._lost.set_result(None)
        if self._fd is not None:
            loop = asyncio.get_running_loop()
            loop.remove_reader(self._fd)
            loop.remove_writer(self._fd)

    def _readable(self) -> None:
        try:
            data = os.read(self._fd, READ_SIZE)
        except BlockingIOError:
            return
        except OSError as exc:
            self._fail(exc)
            return
        if data:
            self._deliver(data)
        else:
            self._fail(None)

    def _writable(self) -> None:
        try:
            n = os.write(self._fd, self._tx)
        except BlockingIOError:
            return
        except OSError as exc:
            self._fail(exc)
            return
        del self._tx[:n]
        if not self._tx:
            asyncio.get_running_loop().remove_writer(self._fd)

    def send(self, data: bytes) -> None:
        if self._fd is None or len(self._tx) + len(data) > self.max_tx_buffer:
            self.stats.tx_dropped += len(data)
            return
        if not self._tx:
            asyncio.get_running_loop().add_writer(self._fd, self._writable)
        self._tx += data
        self.stats.tx_bytes += len(data)


def transport_for_url(
    url: str,
    *,
    clock: Clock = time.monotonic,
    backoff: Backoff = Backoff(),
    tcp_idle_timeout_s: float | None = TCP_IDLE_TIMEOUT_S,
) -> Transport:
    """An unopened transport for ``url`` (see the module docstring); ValueError if the URL is malformed."""
    scheme, _, rest = url.partition(":")
    where, _, number = rest.rpartition(":")
    if not where or not number.isdigit():
        raise ValueError(f"transport URL {url!r}: expected SCHEME:HOST_OR_PATH:NUMBER")
    if scheme in ("udp", "udpout"):
        return UdpTransport(url, where.strip("[]"), int(number), listen=scheme == "udp", clock=clock)
    if scheme == "tcp":
        return TcpTransport(
            url, where.strip("[]"), int(number), idle_timeout_s=tcp_idle_timeout_s, clock=clock, backoff=backoff
        )
    if scheme == "serial":
        return SerialTransport(url, where, int(number), clock=clock, backoff=backoff)
    raise ValueError(f"transport URL {url!r}: unknown scheme {scheme!r} (udp, udpout, tcp, serial)")
