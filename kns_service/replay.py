"""Offline replay: a recording (``docs/recorder.md``) or a pymavlink ``.tlog`` through the
daemon's own :class:`~kns_service.app.NavPipeline` (decode, time alignment, FusionCore,
output predictor, output scheduling), so that the solutions of a recorded session come out
bit for bit as they were sent live.

- A KNS recording carries the daemon's configuration text; it is used unless another
  configuration is given (a different one replays fine but is no longer bit-identical).
  Every INPUT record is handed to the pipeline as it was received (link, bytes, receive
  time), in the recorded order.
- A ``.tlog`` (8-byte big-endian receive time in us since 1970, then one MAVLink frame,
  per record) is fed to the configuration's flight-controller link (or its first mavlink
  input) with the record time as receive time. Stretches that are not records are counted
  (``corrupt_records``, ``skipped_bytes``) and skipped to the next plausible record.
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from pathlib import Path

from .app import NavPipeline
from .config import DaemonConfig, InputConfig, parse_config_text
from .recorder import MAGIC, ReadStats, RecordType, read_session, session_files, session_header, unpack_solution

_STX_V1, _STX_V2 = 0xFE, 0xFD
_MAX_TLOG_STEP_S = 3 * 24 * 3600.0


@dataclass
class ReplayResult:
    """What a replay produced."""

    solutions: list = field(default_factory=list)          # replayed output solutions
    recorded: list = field(default_factory=list)           # solutions in the recording
    chunks: int = 0
    corrupt_records: int = 0
    skipped_bytes: int = 0
    truncated: bool = False
    stats: dict = field(default_factory=dict)              # the pipeline's counters
    config: DaemonConfig | None = None

    @property
    def identical(self) -> bool:
        """Whether the replayed solutions equal the recorded ones, float for float."""
        return bool(self.recorded) and self.first_difference() is None

    def first_difference(self) -> tuple[int, str] | None:
        """(index, field) of the first replayed solution differing from the recorded one,
        ``(n, "count")`` when only the numbers differ, or None."""
        for k, (a, b) in enumerate(zip(self.recorded, self.solutions)):
            name = differing_field(a, b)
            if name is not None:
                return k, name
        if len(self.recorded) != len(self.solutions):
            return min(len(self.recorded), len(self.solutions)), "count"
        return None


def differing_field(a, b) -> str | None:
    """The first field in which two NavSolutions differ exactly (NaN equal to NaN), or None."""
    import numpy as np
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if not np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True):
                return name
        elif isinstance(x, tuple):
            if len(x) != len(y) or any(not _same(p, q) for p, q in zip(x, y)):
                return name
        elif not _same(x, y):
            return name
    return None


def solutions_identical(a, b) -> bool:
    """Field-by-field exact equality of two NavSolutions (NaN equal to NaN, -0.0 to 0.0)."""
    return differing_field(a, b) is None


def _same(x, y) -> bool:
    if isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y):
        return True
    return x == y


def is_tlog(path) -> bool:
    """Whether ``path`` is a MAVLink telemetry log (by suffix, or by not being a recording)."""
    p = Path(path)
    if p.is_dir():
        return False
    if p.suffix.lower() == ".tlog":
        return True
    with open(p, "rb") as f:
        return f.read(len(MAGIC)) != MAGIC


def _frame_len(buf: bytes, i: int) -> int | None:
    """Length of a plausible MAVLink frame header at ``buf[i]``, or None."""
    n = len(buf) - i
    if n < 8:
        return None
    if buf[i] == _STX_V1:
        length = buf[i + 1] + 8
    elif buf[i] == _STX_V2:
        if n < 12 or buf[i + 2] & ~0x01:
            return None
        length = buf[i + 1] + 12 + (13 if buf[i + 2] & 0x01 else 0)
    else:
        return None
    return length if length <= n else None


def tlog_chunks(buf: bytes, result: ReplayResult):
    """Yield ``(t_rx_s, frame)`` of the records of a tlog image; a stretch that starts no
    plausible record (frame header, timestamp within 3 days of the previous one) is skipped
    to the next plausible record and counted once in ``result.corrupt_records``."""
    i, n, last_t, in_garbage = 0, len(buf), None, False
    while i + 8 < n:
        t_s = struct.unpack_from(">Q", buf, i)[0] * 1e-6
        flen = _frame_len(buf, i + 8)
        ok = flen is not None and (last_t is None and t_s > 0.0 or last_t is not None
                                   and abs(t_s - last_t) <= _MAX_TLOG_STEP_S)
        if not ok:
            if not in_garbage:
                result.corrupt_records += 1
                in_garbage = True
            result.skipped_bytes += 1
            i += 1
            continue
        in_garbage = False
        last_t = t_s
        yield t_s, bytes(buf[i + 8:i + 8 + flen])
        i += 8 + flen
    result.skipped_bytes += max(0, n - i)


def _tlog_link(cfg: DaemonConfig) -> InputConfig:
    fc = [i for i in cfg.inputs if i.fc] or [i for i in cfg.inputs if i.protocol == "mavlink"]
    if not fc:
        raise ValueError("replaying a .tlog needs a mavlink input in the configuration")
    return fc[0]


def replay_session(path, config: DaemonConfig | None = None) -> ReplayResult:
    """Replay a KNS recording (a file, or a directory: its newest session) or a ``.tlog``
    through the daemon's pipeline; the result holds the replayed and recorded solutions."""
    result = ReplayResult()
    if is_tlog(path):
        if config is None:
            raise ValueError("replaying a .tlog needs a configuration")
        link = _tlog_link(config).name
        pipe = NavPipeline(config, on_solution=lambda t, sol: result.solutions.append(sol))
        for t_rx, frame in tlog_chunks(Path(path).read_bytes(), result):
            result.chunks += 1
            pipe.on_chunk(link, frame, t_rx)
        result.stats, result.config = pipe.stats(), config
        return result
    first = session_files(path)[0]
    header = session_header(first)
    if config is None:
        config = parse_config_text(header["config_toml"], header.get("config_source") or str(first))
    fields = header["solution_fields"]
    pipe = NavPipeline(config, on_solution=lambda t, sol: result.solutions.append(sol))
    stats = ReadStats()
    for rec in read_session(first, stats):
        if rec.type is RecordType.INPUT:
            result.chunks += 1
            pipe.on_chunk(rec.link, rec.payload, rec.t_s)
        elif rec.type is RecordType.SOLUTION:
            result.recorded.append(unpack_solution(rec.payload, fields))
    result.corrupt_records, result.skipped_bytes = stats.corrupt, stats.skipped_bytes
    result.truncated = stats.truncated
    result.stats, result.config = pipe.stats(), config
    return result


def replay_recording(path, config: DaemonConfig | None = None) -> list:
    """The output solutions (NavSolution) of a recording or ``.tlog`` replayed through the
    daemon's pipeline (see :func:`replay_session` for the counts and the recorded ones)."""
    return replay_session(path, config).solutions
