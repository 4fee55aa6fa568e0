"""Per-source accounting of accepted samples and rejections by reason."""

from __future__ import annotations

import logging
from collections import defaultdict
from enum import StrEnum

log = logging.getLogger(__name__)


class Reason(StrEnum):
    """Why input was rejected; the value is the key in the health report."""

    GARBAGE_BYTES = "garbage_bytes"  # bytes discarded outside any accepted frame (count of bytes)
    CRC = "crc"  # complete frame candidate with a bad checksum
    TRUNCATED = "truncated"  # frame cut short, skipped to the next good frame
    UNKNOWN_MESSAGE = "unknown_message"  # frame of a type the decoder cannot check or parse
    BAD_SOURCE = "bad_source"  # MAVLink system/component id not allowed
    BAD_SIGNATURE = "bad_signature"  # MAVLink 2 signature wrong or replayed
    UNSIGNED = "unsigned"  # unsigned MAVLink frame while signing is required
    LOST_FRAMES = "lost_frames"  # frames missing by the sequence counter (count of frames)
    DUPLICATE = "duplicate"  # frame counter repeated
    REORDERED = "reordered"  # frame behind the newest of its sender (arrived late); frame kept
    COUNTER_RESET = "counter_reset"  # frame counter jumped backwards (device restart); frame kept
    NON_FINITE = "non_finite"  # NaN or infinity in a measured value
    OUT_OF_RANGE = "out_of_range"  # value outside the configured physical limits
    FIX_TOO_LOW = "fix_too_low"  # GNSS fix type below the configured minimum
    STUCK = "stuck"  # measured values repeated bit for bit (a frozen sensor output)
    WRONG_ORIENTATION = "wrong_orientation"  # DISTANCE_SENSOR not looking down
    IGNORED = "ignored"  # well-formed message that maps to no sample (not logged)


# reasons that are the device's own report of its state, not bad input: a receiver without
# a fix yet (every boot, every GNSS outage) is counted, and its first rejection logged at
# info level; the mode logic warns of what the missing fixes mean (gnss->inertial)
DEVICE_STATE_REASONS = frozenset({Reason.FIX_TOO_LOW})


class Counters:
    """Counts per source: accepted samples and each rejection reason.

    The first rejection of each (source, reason) is logged as a warning (at info level for
    the device-state reasons, ``DEVICE_STATE_REASONS``), later ones at debug level;
    ``ignored`` only at debug level.
    """

    def __init__(self) -> None:
        self._counts: defaultdict[str, defaultdict[str, int]] = defaultdict(lambda: defaultdict(int))
        self._logged: set[tuple[str, str]] = set()   # (source, reason) logged at its level

    def accept(self, source: str) -> None:
        """Count one accepted sample of ``source``."""
        self._counts[source]["accepted"] += 1

    def reject(self, source: str, reason: Reason, n: int = 1, *, expected: str = "") -> None:
        """Count ``n`` rejections of ``source`` for ``reason``. ``expected``: why these are
        normal (e.g. bytes before the first frame of a stream joined mid-frame): logged at
        info level, and the first unexplained one is still a warning."""
        self._counts[source][reason.value] += n
        key = (source, reason.value)
        if expected:
            log.log(logging.DEBUG if key in self._logged else logging.INFO,
                    "%s: rejected %d (%s): %s", source, n, reason.value, expected)
            return
        first = key not in self._logged and reason is not Reason.IGNORED
        self._logged.add(key)
        level = (logging.DEBUG if not first else
                 logging.INFO if reason in DEVICE_STATE_REASONS else logging.WARNING)
        log.log(level, "%s: rejected %d (%s)", source, n, reason.value)

    def get(self, source: str, key: Reason | str) -> int:
        """Count of ``key`` (a Reason or ``"accepted"``) for ``source``."""
        counts = self._counts.get(source)
        return counts.get(str(key), 0) if counts else 0

    def total(self, key: Reason | str) -> int:
        """Count of ``key`` summed over all sources."""
        return sum(c.get(str(key), 0) for c in self._counts.values())

    def as_dict(self) -> dict[str, dict[str, int]]:
        """Plain ``{source: {key: count}}`` copy for the health report."""
        return {source: dict(c) for source, c in self._counts.items()}
