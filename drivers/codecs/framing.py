"""Byte-stream deframing shared by the binary codecs: resynchronise after garbage, never lose a good frame."""

from __future__ import annotations

import re
from typing import Generic, TypeVar

from drivers.counters import Counters, Reason

FrameT = TypeVar("FrameT")
MAX_JOIN_BYTES = 280  # the longest frame (MAVLink 2, signed): what a mid-frame join can cost


class Deframer(Generic[FrameT]):
    """Splits a byte stream into checked frames.

    Rule: a candidate starts at a start byte; its header gives its total length; it is a
    frame only if its check passes. A failed candidate costs one byte (the scan resumes
    at the next byte). A candidate that is not complete yet is waited for, unless a
    complete, checked frame starts later in the buffer: then the candidate was truncated
    and is skipped. A frame may end in bytes its check does not cover (``_tail``); the
    scan resumes where the check ends, so such bytes never hide the next frame. Every
    discarded byte is counted as ``garbage_bytes`` on ``source``.

    With ``datagrams`` every ``push`` is one whole datagram (UDP): a candidate still
    incomplete at its end can never complete, so it is counted ``truncated`` and dropped
    there, and bytes of a bad frame never reach into the next datagram.

    Subclasses set ``start`` (a compiled pattern of the start bytes) and implement
    ``_length`` and ``_check``.
    """

    start: re.Pattern[bytes]

    def __init__(self, source: str, counters: Counters, datagrams: bool = False) -> None:
        self._source = source
        self._counters = counters
        self._datagrams = datagrams
        self._buf = bytearray()
        self._covered = 0  # bytes at the buffer head belonging to the last accepted frame
        self._synced = False  # a frame accepted yet: garbage before it is a mid-frame join
        self._unsynced_garbage = 0

    @property
    def pending_bytes(self) -> int:
        """Bytes held while waiting for the rest of a frame."""
        return len(self._buf)

    def _length(self, buf: bytearray, i: int) -> int:
        """Total length of the candidate at ``i``; 0 if its header is incomplete; -1 if impossible."""
        raise NotImplementedError

    def _check(self, frame: bytearray) -> FrameT | Reason:
        """The decoded frame, or the reason the candidate is not a frame."""
        raise NotImplementedError

    def _tail(self, frame: FrameT) -> int:
        """Bytes at the end of an accepted frame that its check does not cover."""
        return 0

    def _later_frame(self, buf: bytearray, pos: int) -> int:
        """Index of the first complete, checked frame at or after ``pos``, or -1."""
        n = len(buf)
        while (m := self.start.search(buf, pos)) is not None:
            k = m.start()
            length = self._length(buf, k)
            if length > 0 and k + length <= n and not isinstance(self._check(buf[k : k + length]), Reason):
                return k
            pos = k + 1
        return -1

    def push(self, data: bytes) -> list[FrameT]:
        """Append ``data``; return the frames completed by it, in stream order."""
        buf = self._buf
        buf += data
        n = len(buf)
        frames: list[FrameT] = []
        pos = garbage = 0
        covered = self._covered
        while True:
            m = self.start.search(buf, pos)
            i = n if m is None else m.start()
            garbage += max(0, i - max(pos, covered))
            pos = i
            if m is None:
                break
            length = self._length(buf, i)
            if length == 0:
                break
            if length < 0:
                garbage += i >= covered
                pos = i + 1
                continue
            if i + length > n:
                j = self._later_frame(buf, i + 1)
                if j < 0:
                    break
                self._counters.reject(self._source, Reason.TRUNCATED)
                garbage += max(0, j - max(i, covered))
                pos = j
                continue
            result = self._check(buf[i : i + length])
            if isinstance(result, Reason):
                self._counters.reject(self._source, result)
                garbage += i >= covered
                pos = i + 1
                continue
            frames.append(result)
            covered = i + length
            pos = covered - self._tail(result)
        del buf[:pos]
        self._covered = max(0, covered - pos)
        if self._datagrams and len(buf) > self._covered:
            self._counters.reject(self._source, Reason.TRUNCATED)
            garbage += len(buf) - self._covered
        if self._datagrams:
            buf.clear()
            self._covered = 0
        if garbage:
            # a stream joined mid-frame (ArduPilot SITL's first datagram: the tail of a frame
            # queued before the socket opened) starts with up to one frame of bytes of no
            # frame: normal; more before the first frame is not (the wrong protocol, say)
            self._unsynced_garbage += 0 if self._synced else garbage
            joined = not self._synced and self._unsynced_garbage <= MAX_JOIN_BYTES
            self._counters.reject(self._source, Reason.GARBAGE_BYTES, garbage,
                                  expected="before the first frame (joined mid-stream)"
                                  if joined else "")
        self._synced = self._synced or bool(frames)
        return frames
