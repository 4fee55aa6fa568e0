"""Health: systemd notification (sd_notify without libsystemd), the periodic health log
line, and source-loss detection.

- :class:`SdNotify` writes datagrams to ``$NOTIFY_SOCKET`` (a path, or ``@name`` for the
  abstract namespace): ``READY=1`` once the daemon runs, ``WATCHDOG=1`` from the fusion loop
  at half of ``$WATCHDOG_USEC``, ``STATUS=...`` (mode and sources), ``STOPPING=1``.
  Without ``$NOTIFY_SOCKET`` every call is a no-op.
- :class:`HealthMonitor` turns the codec counters into per-source rates (samples per
  monotonic second) and rejection counts, reports sources that went silent or came back,
  and formats the health log line and the STATUS line.
"""
from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping
from dataclasses import dataclass, field

log = logging.getLogger(__name__)


class SdNotify:
    """The systemd notification protocol over a unix datagram socket."""

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        path = env.get("NOTIFY_SOCKET", "")
        self.address: str | bytes | None = None
        if path:
            self.address = ("\0" + path[1:]) if path.startswith("@") else path
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        self.watchdog_period_s: float | None = None
        if usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            self.watchdog_period_s = int(usec) / 2e6
        self._sock: socket.socket | None = None
        self._last_watchdog_s = -float("inf")
        self.sent: int = 0
        self.errors: int = 0

    @property
    def enabled(self) -> bool:
        """Whether a notification socket is configured."""
        return self.address is not None

    def notify(self, message: str) -> bool:
        """Send one notification (``KEY=VALUE`` lines); False if it could not be sent."""
        if self.address is None:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            self._sock.sendto(message.encode("utf-8", "replace"), self.address)
        except OSError as exc:
            self.errors += 1
            if self.errors == 1:
                log.warning("sd_notify to %s failed: %s", self.address, exc)
            return False
        self.sent += 1
        return True

    def ready(self, status: str = "") -> None:
        """READY=1 (with a first STATUS=)."""
        self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def status(self, text: str) -> None:
        """STATUS=text (one line)."""
        self.notify("STATUS=" + text.replace("\n", " "))

    def watchdog(self, now_s: float) -> None:
        """WATCHDOG=1, at most every half watchdog period (1 s when systemd gave none)."""
        period = self.watchdog_period_s or 1.0
        if now_s - self._last_watchdog_s >= period:
            if self.notify("WATCHDOG=1"):
                self._last_watchdog_s = now_s

    def stopping(self) -> None:
        """STOPPING=1."""
        self.notify("STOPPING=1\nSTATUS=stopping")

    def close(self) -> None:
        """Close the socket."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None


@dataclass
class _SourceState:
    accepted: int = 0
    last_change_s: float = 0.0
    lost: bool = False
    rate_hz: float = 0.0


@dataclass
class HealthMonitor:
    """Per-source rates and rejections from ``Counters.as_dict()`` snapshots.

    ``update(counts, now_s)`` is called periodically with the merged counters of all codecs;
    it returns the (source, event) pairs of sources that went silent (``"lost"``) for
    longer than ``source_timeout_s`` or came back (``"back"``)."""

    source_timeout_s: float = 1.0
    _sources: dict[str, _SourceState] = field(default_factory=dict)
    _last_counts: dict[str, dict[str, int]] = field(default_factory=dict)
    _last_s: float | None = None
    period_rejections: dict[str, dict[str, int]] = field(default_factory=dict)

    def update(self, counts: dict[str, dict[str, int]], now_s: float) -> list[tuple[str, str]]:
        """Rates since the previous call; returns source loss/recovery events."""
        dt = None if self._last_s is None else now_s - self._last_s
        events: list[tuple[str, str]] = []
        self.period_rejections = {}
        for source, c in counts.items():
            st = self._sources.setdefault(source, _SourceState(last_change_s=now_s))
            prev = self._last_counts.get(source, {})
            n_acc = c.get("accepted", 0)
            d_acc = n_acc - prev.get("accepted", 0)
            rej = {k: v - prev.get(k, 0) for k, v in c.items()
                   if k not in ("accepted", "ignored") and v - prev.get(k, 0) > 0}
            if rej:
                self.period_rejections[source] = rej
            if dt:
                st.rate_hz = d_acc / dt
            if d_acc > 0:
                st.last_change_s = now_s
                if st.lost:
                    st.lost = False
                    events.append((source, "back"))
            elif n_acc > 0 and not st.lost and now_s - st.last_change_s > self.source_timeout_s:
                st.lost = True
                events.append((source, "lost"))
            st.accepted = n_acc
        self._last_counts = {s: dict(c) for s, c in counts.items()}
        self._last_s = now_s
        return events

    def rates(self) -> dict[str, float]:
        """Samples per second of each source that ever delivered one."""
        return {s: st.rate_hz for s, st in self._sources.items() if st.accepted > 0}

    def lost_sources(self) -> list[str]:
        """Sources currently reported lost."""
        return [s for s, st in self._sources.items() if st.lost]


def format_rates(rates: dict[str, float]) -> str:
    """``src=12.3Hz`` pairs, sorted by source."""
    return " ".join(f"{s}={r:.1f}Hz" for s, r in sorted(rates.items()))


def format_rejections(rej: dict[str, dict[str, int]]) -> str:
    """``src:reason=n`` items, or ``none``."""
    items = [f"{s}:{k}={v}" for s, c in sorted(rej.items()) for k, v in sorted(c.items())]
    return " ".join(items) if items else "none"
