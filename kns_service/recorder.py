"""Recorder: every raw input chunk (with its receive time and link), every output frame and
the solution behind every output, to rotating files; and the reader of those files.

The format is documented in ``docs/recorder.md``: a file is an 8-byte magic followed by
records ``<type u8, link u8, reserved u16, length u32, t_s f64> payload crc32``; the first
record of every file is the SESSION record (JSON: session id, part number, link names, the
daemon's configuration text). Writes are buffered, flushed every ``flush_period_s`` and on
shutdown (with fsync).
"""
from __future__ import annotations

import dataclasses
import datetime
import json
import logging
import os
import struct
import time
import uuid
import zlib
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

MAGIC = b"KNSREC\x00\x01"
SUFFIX = ".knsrec"
_HEADER = struct.Struct("<BBHId")
_CRC = struct.Struct("<I")
NO_LINK = 255
MAX_PAYLOAD = 16 << 20


# flags of an INPUT record (the header's u16): the processing lag and whether outputs were
# built for the chunk, so that a replay decides as the live daemon did
INPUT_LAG_MS_MAX = 0x7FFF        # lag of the chunk's processing behind its receive time, ms
INPUT_NO_OUTPUTS = 0x8000        # processed in a backlog: no outputs built for it


def input_flags(lag_ms: int, outputs: bool) -> int:
    """The INPUT record flags of a chunk processed ``lag_ms`` after its arrival."""
    return min(max(int(lag_ms), 0), INPUT_LAG_MS_MAX) | (0 if outputs else INPUT_NO_OUTPUTS)


def parse_input_flags(flags: int) -> tuple[int, bool]:
    """(lag ms, outputs built) of INPUT record flags."""
    return flags & INPUT_LAG_MS_MAX, not flags & INPUT_NO_OUTPUTS


class RecordType(IntEnum):
    """Record types."""

    SESSION = 1     # JSON header, first record of every file
    INPUT = 2       # raw bytes received on a link; t = receive time (monotonic s)
    OUTPUT = 3      # one frame sent on a link; t = send time (monotonic s)
    SOLUTION = 4    # the NavSolution behind an output instant (pack_solution); t = send time
    EVENT = 5       # JSON {"kind": ..., "text": ...}: mode changes, faults, start, stop


@dataclass(frozen=True)
class Record:
    """One record read back."""

    type: RecordType
    link: str | None
    t_s: float
    payload: bytes
    file: str = ""
    flags: int = 0              # INPUT records: see input_flags


# --- solutions ---------------------------------------------------------------------------
def pack_solution(sol) -> bytes:
    """Exact binary image of a NavSolution-like dataclass: per field (in declaration order)
    a tag and its value: ``d`` float64, ``q`` int64, ``?`` bool, ``s`` utf-8 string (u16
    length), ``t`` tuple of float64 (u8 count), ``a`` float64 array (u8 ndim, u16 dims),
    ``n`` None."""
    out = bytearray()
    for f in dataclasses.fields(sol):
        v = getattr(sol, f.name)
        if isinstance(v, (bool, np.bool_)):
            out += b"?" + struct.pack("<?", bool(v))
        elif isinstance(v, (int, np.integer)):
            out += b"q" + struct.pack("<q", int(v))
        elif isinstance(v, (float, np.floating)):
            out += b"d" + struct.pack("<d", float(v))
        elif isinstance(v, str):
            raw = v.encode()
            out += b"s" + struct.pack("<H", len(raw)) + raw
        elif isinstance(v, tuple):
            out += b"t" + struct.pack("<B", len(v)) + struct.pack(f"<{len(v)}d", *map(float, v))
        elif isinstance(v, np.ndarray):
            a = np.ascontiguousarray(v, dtype="<f8")
            out += b"a" + struct.pack("<B", a.ndim) + struct.pack(f"<{a.ndim}H", *a.shape)
            out += a.tobytes()
        elif v is None:
            out += b"n"
        else:
            raise TypeError(f"pack_solution: field {f.name} of type {type(v).__name__}")
    return bytes(out)


def unpack_values(data: bytes) -> list:
    """The field values of a :func:`pack_solution` image, in order."""
    values, i = [], 0
    while i < len(data):
        tag = data[i:i + 1]
        i += 1
        if tag == b"?":
            values.append(struct.unpack_from("<?", data, i)[0]); i += 1
        elif tag == b"q":
            values.append(struct.unpack_from("<q", data, i)[0]); i += 8
        elif tag == b"d":
            values.append(struct.unpack_from("<d", data, i)[0]); i += 8
        elif tag == b"s":
            n = struct.unpack_from("<H", data, i)[0]; i += 2
            values.append(data[i:i + n].decode()); i += n
        elif tag == b"t":
            n = data[i]; i += 1
            values.append(tuple(struct.unpack_from(f"<{n}d", data, i))); i += 8 * n
        elif tag == b"a":
            nd = data[i]; i += 1
            shape = struct.unpack_from(f"<{nd}H", data, i); i += 2 * nd
            count = int(np.prod(shape))
            values.append(np.frombuffer(data, "<f8", count, i).reshape(shape).copy()); i += 8 * count
        elif tag == b"n":
            values.append(None)
        else:
            raise ValueError(f"unpack_values: unknown tag {tag!r} at {i - 1}")
    return values


def unpack_solution(data: bytes, field_names: list[str]):
    """NavSolution from a :func:`pack_solution` image whose fields are ``field_names``."""
    from .fusion import NavSolution
    values = dict(zip(field_names, unpack_values(data)))
    known = {f.name for f in dataclasses.fields(NavSolution)}
    return NavSolution(**{k: v for k, v in values.items() if k in known})


def solution_field_names() -> list[str]:
    """Field names of NavSolution, in the order pack_solution writes them."""
    from .fusion import NavSolution
    return [f.name for f in dataclasses.fields(NavSolution)]


# --- writing -----------------------------------------------------------------------------
class Recorder:
    """Writes one session to rotating files in ``cfg.path``.

    ``links``: link names (their index is the record's link byte); ``config_text``: the
    daemon's configuration (stored in every SESSION record, so that replay needs nothing
    else); ``wall_clock``: for file names and the session start only."""

    def __init__(self, cfg, links: list[str], *, config_text: str = "", config_source: str = "",
                 wall_clock=None, version: str = "") -> None:
        self.cfg = cfg
        self.links = list(links)
        self._index = {name: k for k, name in enumerate(self.links)}
        self._config_text = config_text
        self._config_source = config_source
        self._wall_clock = wall_clock or time.time
        self._version = version
        self.dir = Path(cfg.path)
        self.session = uuid.uuid4().hex[:12]
        self.part = -1
        self.max_bytes = int(cfg.max_file_mb * (1 << 20))
        self._file = None
        self._bytes = 0
        self.paths: list[Path] = []
        self.records = 0
        self.write_errors = 0
        self._started = self._wall_clock()

    def open(self) -> None:
        """Create the directory and begin the first file."""
        self.dir.mkdir(parents=True, exist_ok=True)
        self._rotate()

    @property
    def path(self) -> Path | None:
        """The file being written."""
        return self.paths[-1] if self.paths else None

    def _rotate(self) -> None:
        self._close_file()
        self.part += 1
        stamp = datetime.datetime.fromtimestamp(self._started, datetime.timezone.utc)
        name = f"kns-{stamp:%Y%m%dT%H%M%SZ}-{self.session}-{self.part:04d}{SUFFIX}"
        p = self.dir / name
        self._file = open(p, "wb", buffering=1 << 20)
        self._file.write(MAGIC)
        self._bytes = len(MAGIC)
        self.paths.append(p)
        header = {"format": 1, "session": self.session, "part": self.part,
                  "started_unix_s": self._started, "kns_version": self._version,
                  "links": self.links, "solution_fields": solution_field_names(),
                  "config_source": self._config_source, "config_toml": self._config_text}
        self._write(RecordType.SESSION, NO_LINK, 0.0, json.dumps(header).encode())
        self._prune()
        log.info("recording to %s", p)

    def _prune(self) -> None:
        files = sorted(self.dir.glob(f"kns-*{SUFFIX}"))
        for old in files[:max(0, len(files) - self.cfg.max_files)]:
            if old not in self.paths[-1:]:
                try:
                    old.unlink()
                except OSError as exc:
                    log.warning("recorder: cannot remove %s: %s", old, exc)

    def _write(self, rtype: int, link: int, t_s: float, payload: bytes, flags: int = 0) -> None:
        if self._file is None:
            return
        head = _HEADER.pack(rtype, link, flags, len(payload), t_s)
        crc = zlib.crc32(payload, zlib.crc32(head))
        try:
            self._file.write(head)
            self._file.write(payload)
            self._file.write(_CRC.pack(crc))
        except OSError as exc:
            self.write_errors += 1
            if self.write_errors == 1:
                log.error("recorder: write failed (%s); recording stops", exc)
            self._release_file()
            return
        self._bytes += _HEADER.size + len(payload) + _CRC.size
        self.records += 1
        if self._bytes >= self.max_bytes and rtype != RecordType.SESSION:
            self._rotate()

    def input(self, link: str, t_rx_s: float, data: bytes, flags: int = 0) -> None:
        """One received chunk; ``flags``: :func:`input_flags` of its processing."""
        self._write(RecordType.INPUT, self._index[link], t_rx_s, data, flags)

    def output(self, link: str, t_s: float, frame: bytes) -> None:
        """One sent frame."""
        if self.cfg.outputs:
            self._write(RecordType.OUTPUT, self._index.get(link, NO_LINK), t_s, frame)

    def solution(self, t_s: float, sol) -> None:
        """The solution behind an output instant."""
        if self.cfg.solutions:
            self._write(RecordType.SOLUTION, NO_LINK, t_s, pack_solution(sol))

    def event(self, t_s: float, kind: str, text: str) -> None:
        """A human-readable event (mode change, fault, start, stop)."""
        self._write(RecordType.EVENT, NO_LINK, t_s, json.dumps({"kind": kind, "text": text}).encode())

    def flush(self) -> None:
        """Push the buffer to the file."""
        if self._file is not None:
            try:
                self._file.flush()
            except OSError as exc:
                self.write_errors += 1
                log.error("recorder: flush failed: %s", exc)

    def _close_file(self) -> None:
        if self._file is not None:
            try:
                self._file.flush()
                os.fsync(self._file.fileno())
            except OSError as exc:
                log.error("recorder: closing %s failed: %s", self.path, exc)
            self._release_file()

    def _release_file(self) -> None:
        """Close the file descriptor whatever the buffer's fate: after a write error the
        buffered tail cannot be written (it is lost, and counted in write_errors)."""
        f, self._file = self._file, None
        try:
            f.close()
        except OSError:
            pass

    def close(self) -> None:
        """Flush, fsync and close the file."""
        self._close_file()


# --- reading -----------------------------------------------------------------------------
@dataclass
class ReadStats:
    """What reading found: good records, corrupt ones (CRC or header) and skipped bytes."""

    records: int = 0
    corrupt: int = 0
    skipped_bytes: int = 0
    truncated: bool = False


def _plausible(buf: bytes, i: int) -> int | None:
    """Length of a record with a valid header and CRC at ``buf[i]``, else None."""
    if i + _HEADER.size + _CRC.size > len(buf):
        return None
    rtype, _, reserved, length, _ = _HEADER.unpack_from(buf, i)
    if rtype not in RecordType._value2member_map_ or length > MAX_PAYLOAD or (
            reserved and rtype != RecordType.INPUT):
        return None
    end = i + _HEADER.size + length
    if end + _CRC.size > len(buf):
        return None
    crc = zlib.crc32(memoryview(buf)[i:end])
    return end + _CRC.size - i if crc == _CRC.unpack_from(buf, end)[0] else None


def read_file(path, stats: ReadStats | None = None):
    """Yield the records of one recording file; corrupt stretches are skipped (resync on
    the next record with a valid CRC) and counted in ``stats``."""
    stats = stats if stats is not None else ReadStats()
    p = Path(path)
    buf = p.read_bytes()
    if not buf.startswith(MAGIC):
        raise ValueError(f"{p}: not a KNS recording (bad magic: it does not start with the "
                         f"recorder's KNSREC header)")
    links: list[str] = []
    i = len(MAGIC)
    while i < len(buf):
        n = _plausible(buf, i)
        if n is None:
            j = i + 1
            while j < len(buf) and _plausible(buf, j) is None:
                j += 1
            stats.skipped_bytes += j - i
            if j >= len(buf):
                stats.truncated = True          # no record after it: a cut-off tail
                break
            stats.corrupt += 1
            i = j
            continue
        rtype, link, flags, length, t_s = _HEADER.unpack_from(buf, i)
        payload = buf[i + _HEADER.size:i + _HEADER.size + length]
        i += n
        stats.records += 1
        rt = RecordType(rtype)
        if rt is RecordType.SESSION:
            links = json.loads(payload)["links"]
        name = links[link] if link != NO_LINK and link < len(links) else None
        yield Record(rt, name, t_s, payload, str(p), flags)


def session_header(path) -> dict:
    """The SESSION record of a recording file."""
    for rec in read_file(path):
        if rec.type is RecordType.SESSION:
            return json.loads(rec.payload)
        break
    raise ValueError(f"{path}: no SESSION record at the start (the file is cut off before its "
                     f"header ends, or corrupt there): nothing to replay with")


def session_files(path) -> list[Path]:
    """The files of the session ``path`` belongs to, from its part on, in order (a file not
    named as the recorder names its parts: that file alone). A directory stands for its
    most recent session (from its first part kept)."""
    p = Path(path)
    if p.is_dir():
        files = sorted(p.glob(f"kns-*{SUFFIX}"))
        if not files:
            raise FileNotFoundError(f"{p}: no {SUFFIX} files")
        newest = max(files, key=lambda f: f.stat().st_mtime)
        session = session_header(newest)["session"]
        return sorted(f for f in files if f"-{session}-" in f.name)
    header = session_header(p)
    parts = sorted(p.parent.glob(f"kns-*-{header['session']}-*{SUFFIX}"))
    if p not in parts:                  # renamed: it stands alone
        return [p]
    return [f for f in parts if f.name >= p.name]


def read_session(path, stats: ReadStats | None = None):
    """Yield the records of a whole session (all its files from ``path`` on)."""
    stats = stats if stats is not None else ReadStats()
    for f in session_files(path):
        yield from read_file(f, stats)
