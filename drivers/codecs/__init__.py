"""Protocol codecs without I/O: bytes in, typed samples out (``Codec``)."""

from __future__ import annotations

from typing import Protocol

from drivers.counters import Counters
from drivers.samples import Sample


class Codec(Protocol):
    """What every codec offers the daemon."""

    counters: Counters
    frames_admitted: int  # valid frames from the link's own device(s): whom the link answers

    @property
    def pending_bytes(self) -> int:
        """Bytes held while waiting for the rest of a frame."""

    def feed(self, data: bytes, t_rx_s: float) -> list[Sample]:
        """Samples completed by ``data``, received at ``t_rx_s`` (injected monotonic clock, s)."""
