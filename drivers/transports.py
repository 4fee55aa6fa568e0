"""Byte transports behind one asyncio interface, chosen by URL.

- ``udp:HOST:PORT``     bind and listen; ``send`` answers the peer: the one pinned at
                        construction (``peer``), else the sender last accepted by the owner
                        (:meth:`UdpTransport.accept_peer`, called for a datagram that held a
                        valid frame from an allowed system); before that, nothing is sent.
                        Any other datagram is delivered for decoding and changes nothing.
- ``udpout:HOST:PORT``  send to HOST:PORT (a connected socket: only its replies are received).
- ``tcp:HOST:PORT``     client; reconnects with exponential backoff when the peer closes,
                        errors, or stays silent longer than ``idle_timeout_s``.
- ``serial:PATH:BAUD``  pyserial port on a non-blocking fd watched by the event loop;
                        reopens PATH with exponential backoff after the device goes away.

Every received chunk is stamped at arrival: with the injected monotonic clock, or for UDP
(``kernel_stamps``) with the kernel's receive time of the datagram (``SO_TIMESTAMPNS``,
CLOCK_REALTIME, converted to the monotonic clock), so that a datagram that waited in the
socket while the process was busy or stopped keeps its true arrival time. UDP sockets are
drained completely on every wake-up and ask for a receive buffer large enough for a few
seconds of a 1 kHz IMU (``SO_RCVBUFFORCE`` where permitted, else ``SO_RCVBUF`` up to
``net.core.rmem_max``); what the kernel drops is read back (``SO_MEMINFO``) and counted.
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket
import struct
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass

import serial

log = logging.getLogger(__name__)

Clock = Callable[[], float]
READ_SIZE = 65536  # bytes asked of one TCP or serial read
TCP_IDLE_TIMEOUT_S = 5.0  # default: a TCP connection silent this long is taken as lost
RX_QUEUE_CHUNKS = 65536  # chunks held for the owner; the oldest is dropped (and counted) beyond
UDP_RCVBUF_BYTES = 16 << 20  # receive buffer asked (as the kernel accounts it): ~18 000 small datagrams
UDP_MAX_READS_PER_WAKE = 512  # datagrams read per readiness callback before yielding the loop
# Linux socket options (values of <asm-generic/socket.h>)
SO_RCVBUFFORCE = 33
SO_TIMESTAMPNS = 35  # also the SCM type of the ancillary timestamp
SO_MEMINFO = 55
SK_MEMINFO_DROPS = 8  # index of the drop count in SO_MEMINFO's array of u32
_TIMESPEC = struct.Struct("qq")
_ANCILLARY_BYTES = socket.CMSG_SPACE(_TIMESPEC.size)
# a kernel stamp is plausible from this long before the read (s): older than any backlog
# the receive buffer can hold at the rates served; else (a wall-clock step) the read time
KERNEL_STAMP_MAX_AGE_S = 30.0
KERNEL_STAMP_MAX_AHEAD_S = 1e-3  # ... to this long after it (s; the offsets read a moment apart)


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
    """Counters of one transport: ``rx_dropped`` chunks lost to a full receive queue,
    ``rx_dropped_kernel`` datagrams the kernel dropped (receive buffer full),
    ``kernel_stamp_fallbacks`` datagrams stamped at reading (no plausible kernel stamp),
    ``tx_dropped`` bytes not sent (not connected, or send buffer full), ``tx_no_peer``
    bytes not sent because no peer is known yet (a listening UDP link nobody has
    validly spoken to), ``peer_changes`` times the reply peer moved."""

    rx_bytes: int = 0
    rx_chunks: int = 0
    rx_dropped: int = 0
    rx_dropped_kernel: int = 0
    kernel_stamp_fallbacks: int = 0
    tx_bytes: int = 0
    tx_dropped: int = 0
    tx_no_peer: int = 0
    peer_changes: int = 0
    errors: int = 0
    reconnects: int = 0
    connected: bool = False

    def as_dict(self) -> dict[str, int | bool]:
        """Plain copy for the health report."""
        return asdict(self)


Chunk = tuple[bytes, float, object]  # (data, receive time s, sender address or None)


class Transport:
    """Common part: a bounded queue of ``(bytes, t_rx_s, sender)`` chunks filled by the I/O
    callbacks, read one by one (:meth:`recv`) or all at once (:meth:`drain`);
    ``on_data``, when set, is called after every chunk queued."""

    def __init__(self, url: str, *, clock: Clock = time.monotonic,
                 queue_size: int = RX_QUEUE_CHUNKS) -> None:
        self.url = url
        self.stats = TransportStats()
        self.on_data: Callable[[], None] | None = None
        self._clock = clock
        self._rx: deque[Chunk] = deque()
        self._queue_size = queue_size
        self._rx_event = asyncio.Event()
        self._up = asyncio.Event()
        self._closed = False

    async def open(self) -> None:
        """Start the transport (stream transports connect in the background)."""
        raise NotImplementedError

    def send(self, data: bytes) -> None:
        """Queue ``data`` for sending without blocking; dropped and counted when it cannot be sent."""
        raise NotImplementedError

    async def close(self) -> None:
        """Stop; a pending or later ``recv`` raises TransportClosed once the queue is empty."""
        self._closed = True
        self._set_connected(False)
        self._rx_event.set()

    @property
    def closed(self) -> bool:
        return self._closed

    async def recv(self) -> tuple[bytes, float]:
        """Next received chunk and its receive time (clock s)."""
        while not self._rx:
            if self._closed:
                raise TransportClosed(self.url)
            self._rx_event.clear()
            await self._rx_event.wait()
        data, t_rx, _ = self._rx.popleft()
        return data, t_rx

    def drain(self) -> list[Chunk]:
        """Every queued chunk, oldest first (the queue is left empty)."""
        out = list(self._rx)
        self._rx.clear()
        return out

    async def wait_connected(self) -> None:
        """Return once the transport is connected (immediately for UDP after ``open``)."""
        await self._up.wait()

    def _set_connected(self, up: bool) -> None:
        self.stats.connected = up
        (self._up.set if up else self._up.clear)()

    def _deliver(self, data: bytes, t_rx_s: float | None = None, sender=None) -> None:
        if self._closed:
            return
        self.stats.rx_bytes += len(data)
        self.stats.rx_chunks += 1
        if len(self._rx) >= self._queue_size:
            self._rx.popleft()
            self.stats.rx_dropped += 1
        self._rx.append((data, self._clock() if t_rx_s is None else t_rx_s, sender))
        self._rx_event.set()
        if self.on_data is not None:
            self.on_data()


class UdpTransport(Transport):
    """UDP: ``listen`` binds (host, port) and answers its peer (see the module docstring);
    otherwise a socket connected to (host, port). ``kernel_stamps``: stamp datagrams with
    the kernel's receive time (``wall`` is the realtime clock it is converted with)."""

    def __init__(self, url: str, host: str, port: int, *, listen: bool,
                 peer: tuple[str, int] | None = None, kernel_stamps: bool = False,
                 wall: Clock = time.time, rcvbuf_bytes: int = UDP_RCVBUF_BYTES, **kwargs) -> None:
        super().__init__(url, **kwargs)
        self._address = (host, port)
        self._listen = listen
        self._pinned = peer is not None
        self._peer_wanted = peer
        self._peer: tuple | None = None
        self._kernel_stamps = kernel_stamps
        self._wall = wall
        self._rcvbuf_wanted = rcvbuf_bytes
        self.rcvbuf_bytes = 0
        self._sock: socket.socket | None = None
        self._drops0 = 0

    @property
    def local_address(self) -> tuple:
        """The bound (host, port), e.g. to learn an ephemeral port."""
        return self._sock.getsockname()

    @property
    def socket(self) -> socket.socket | None:
        """The open datagram socket, or None before open."""
        return self._sock

    @property
    def peer(self) -> tuple | None:
        """Where ``send`` goes: the pinned or accepted peer (listening), the remote (else)."""
        return self._peer

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        family, _, _, _, addr = (await loop.getaddrinfo(*self._address, type=socket.SOCK_DGRAM))[0]
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            self.rcvbuf_bytes = _enlarge_rcvbuf(sock, self._rcvbuf_wanted)
            if self._kernel_stamps:
                sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            if self._listen:
                sock.bind(addr)
                if self._pinned:
                    self._peer = (await loop.getaddrinfo(*self._peer_wanted, family=family,
                                                         type=socket.SOCK_DGRAM))[0][4]
            else:
                sock.connect(addr)
                self._peer = addr
        except BaseException:
            sock.close()
            raise
        self._sock = sock
        self._drops0 = self.kernel_drops()
        loop.add_reader(sock.fileno(), self._readable_socket)
        self._set_connected(True)

    def accept_peer(self, addr) -> None:
        """``addr`` sent a datagram the owner accepted: answer it from now on (unless the
        peer is pinned, or this is not a listening socket)."""
        if self._listen and not self._pinned and addr is not None and addr != self._peer:
            self._peer = addr
            self.stats.peer_changes += 1

    def kernel_drops(self) -> int:
        """Datagrams the kernel dropped on this socket (receive buffer full) since it was
        opened; 0 where the kernel does not tell."""
        if self._sock is None:
            return 0
        try:
            info = self._sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, 4 * (SK_MEMINFO_DROPS + 1))
        except OSError:
            return 0
        drops = struct.unpack_from("I", info, 4 * SK_MEMINFO_DROPS)[0] - self._drops0
        self.stats.rx_dropped_kernel = drops
        return drops

    def _stamp(self, ancdata) -> float:
        now = self._clock()
        for level, kind, data in ancdata:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
                sec, nsec = _TIMESPEC.unpack_from(data)
                t = sec + nsec * 1e-9 - (self._wall() - now)
                if now - KERNEL_STAMP_MAX_AGE_S <= t <= now + KERNEL_STAMP_MAX_AHEAD_S:
                    return t
        self.stats.kernel_stamp_fallbacks += 1
        return now

    def _readable_socket(self) -> None:
        sock = self._sock
        for _ in range(UDP_MAX_READS_PER_WAKE):
            try:
                if self._kernel_stamps:
                    data, anc, _, addr = sock.recvmsg(READ_SIZE, _ANCILLARY_BYTES)
                    t = self._stamp(anc)
                else:
                    data, addr = sock.recvfrom(READ_SIZE)
                    t = None
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:         # e.g. ICMP port unreachable on a connected socket
                self.stats.errors += 1
                log.debug("%s: %s", self.url, exc)
                continue
            self._deliver(data, t, addr)

    def send(self, data: bytes) -> None:
        if self._sock is None or self._closed:
            self.stats.tx_dropped += len(data)
            return
        if self._peer is None:
            self.stats.tx_no_peer += len(data)
            return
        try:
            if self._listen:
                self._sock.sendto(data, self._peer)
            else:
                self._sock.send(data)
        except OSError as exc:             # buffer full, or the peer's port unreachable
            self.stats.tx_dropped += len(data)
            log.debug("%s: send: %s", self.url, exc)
            return
        self.stats.tx_bytes += len(data)

    async def close(self) -> None:
        if self._sock is not None:
            try:
                asyncio.get_running_loop().remove_reader(self._sock.fileno())
            except (RuntimeError, ValueError):
                pass
            self.kernel_drops()
            self._sock.close()
        await super().close()


def _enlarge_rcvbuf(sock: socket.socket, want: int) -> int:
    """Ask for a ``want``-byte receive buffer (forced where the process may, else capped by
    net.core.rmem_max); the buffer obtained as the kernel accounts it (twice the value set:
    a small datagram takes ~0.9 KB of it on loopback), bytes."""
    for option in (SO_RCVBUFFORCE, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, want // 2)
            break
        except OSError:
            continue
    return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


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


def parse_host_port(text: str) -> tuple[str, int]:
    """(host, port) of ``HOST:PORT`` (``[v6]:PORT`` allowed); ValueError if malformed."""
    host, _, number = text.rpartition(":")
    if not host or not number.isdigit() or not 0 < int(number) < 65536:
        raise ValueError(f"{text!r}: expected HOST:PORT")
    return host.strip("[]"), int(number)


def transport_for_url(
    url: str,
    *,
    clock: Clock = time.monotonic,
    backoff: Backoff = Backoff(),
    tcp_idle_timeout_s: float | None = TCP_IDLE_TIMEOUT_S,
    kernel_stamps: bool = False,
    peer: str = "",
) -> Transport:
    """An unopened transport for ``url`` (see the module docstring); ValueError if the URL is
    malformed. ``kernel_stamps`` and ``peer`` (``HOST:PORT``, pinned) apply to UDP."""
    scheme, _, rest = url.partition(":")
    where, _, number = rest.rpartition(":")
    if not where or not number.isdigit():
        raise ValueError(f"transport URL {url!r}: expected SCHEME:HOST_OR_PATH:NUMBER")
    if scheme in ("udp", "udpout"):
        return UdpTransport(url, where.strip("[]"), int(number), listen=scheme == "udp", clock=clock,
                            kernel_stamps=kernel_stamps,
                            peer=parse_host_port(peer) if peer and scheme == "udp" else None)
    if scheme == "tcp":
        return TcpTransport(
            url, where.strip("[]"), int(number), idle_timeout_s=tcp_idle_timeout_s, clock=clock, backoff=backoff
        )
    if scheme == "serial":
        return SerialTransport(url, where, int(number), clock=clock, backoff=backoff)
    raise ValueError(f"transport URL {url!r}: unknown scheme {scheme!r} (udp, udpout, tcp, serial)")
