"""The fusion core's recent past, for a rollback: a snapshot of its navigation state every
``period_s`` of fusion time and every sample pushed since the oldest snapshot kept, back
``horizon_s``. A rollback restores the latest snapshot before a time and re-runs the
samples pushed after it (docs/spoofing.md, Response). Pure bookkeeping: no I/O, no clock."""
from __future__ import annotations

import copy
from collections import deque


class History:
    """Snapshots (fusion s, push index, state) and the pushed samples (push index, fusion s,
    sample) since the oldest snapshot kept."""

    def __init__(self, horizon_s: float, period_s: float):
        self.horizon_s = horizon_s
        self.period_s = period_s
        self._snapshots: deque = deque()
        self._samples: deque = deque()
        self._n = 0                                   # samples recorded so far

    def due(self, t_s: float) -> bool:
        """Whether a snapshot is due at fusion time ``t_s``."""
        return not self._snapshots or t_s - self._snapshots[-1][0] >= self.period_s

    def snapshot(self, t_s: float, state: dict, memo: dict) -> None:
        """Keep a deep copy of ``state`` (attribute -> value) as of fusion time ``t_s``,
        before the next sample; objects in ``memo`` (id -> object) are shared, not copied.
        Snapshots and samples older than the horizon are dropped, but for the latest
        snapshot at or before it."""
        self._snapshots.append((t_s, self._n, copy.deepcopy(state, dict(memo))))
        while len(self._snapshots) > 1 and t_s - self._snapshots[1][0] >= self.horizon_s:
            self._snapshots.popleft()
        first = self._snapshots[0][1]
        while self._samples and self._samples[0][0] < first:
            self._samples.popleft()

    def record(self, sample, t_s: float) -> None:
        """One sample pushed at fusion time ``t_s`` (after any snapshot of this instant)."""
        if self._snapshots:
            self._samples.append((self._n, t_s, sample))
        self._n += 1

    def before(self, t_s: float, memo: dict):
        """(fusion s, a copy of the state, the samples pushed since as (fusion s, sample))
        of the latest snapshot at or before ``t_s`` -- the oldest kept when none is -- or
        None without a snapshot."""
        if not self._snapshots:
            return None
        snap = self._snapshots[0]
        for s in self._snapshots:
            if s[0] <= t_s:
                snap = s
        t_snap, n, state = snap
        return (t_snap, copy.deepcopy(state, dict(memo)),
                [(t, s) for i, t, s in self._samples if i >= n])

    def clear(self) -> None:
        """Forget everything (after a rollback: the past before it is not to be re-run)."""
        self._snapshots.clear()
        self._samples.clear()
