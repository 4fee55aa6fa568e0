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
  (``corrupt_records``, ``skipped_bytes``) and skipped to the next plausible record, by the
  same record splitter as the log reader (:func:`drivers.logs.tlog.split_tlog`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from drivers.logs.tlog import split_tlog

from .app import NavPipeline
from .config import DaemonConfig, InputConfig, parse_config_text
from .recorder import (MAGIC, SUFFIX, ReadStats, RecordType, parse_input_flags, read_session,
                       session_files, session_header, unpack_solution)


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
    """Whether ``path`` is a MAVLink telemetry log (by suffix, or by not being a recording);
    a ``.knsrec`` file never is."""
    p = Path(path)
    if p.is_dir() or p.suffix.lower() == SUFFIX:
        return False
    if p.suffix.lower() == ".tlog":
        return True
    with open(p, "rb") as f:
        return f.read(len(MAGIC)) != MAGIC


def tlog_chunks(buf: bytes, result: ReplayResult):
    """Yield ``(t_rx_s, frame)`` of the records of a tlog image (split by
    :func:`drivers.logs.tlog.split_tlog`); a stretch that starts no plausible record is
    skipped to the next plausible record and counted once in ``result.corrupt_records``,
    every skipped byte in ``result.skipped_bytes``."""
    def skipped(nbytes: int, corrupt: bool) -> None:
        result.corrupt_records += corrupt
        result.skipped_bytes += nbytes
    for t_s, _msgid, frame in split_tlog(buf, skipped):
        yield t_s, frame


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
            lag_ms, outputs = parse_input_flags(rec.flags)
            pipe.on_chunk(rec.link, rec.payload, rec.t_s, lag_ms=lag_ms, outputs=outputs)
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
