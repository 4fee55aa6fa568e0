"""Filter consistency monitor: the windowed normalized innovation squared (NIS) of every
measurement update against its chi-square bound, for B realizations.

For a consistent filter an update's NIS is chi-square with ``dof`` degrees of freedom, so
``r = NIS / dof`` has mean 1 and variance ``2 / dof``. The monitor keeps, per measurement
name, the exponentially weighted mean of ``r`` over about ``window`` updates
(``m <- lam m + (1 - lam) r``, ``lam = 1 - 1 / window``). Its variance under consistency is
``(1 - lam) / (1 + lam) * 2 / dof``: that of ``chi2(nu) / nu`` with
``nu = dof (1 + lam) / (1 - lam)`` degrees of freedom, whose ``probability`` quantile is
the bound. A rejected (gated-out) innovation enters at the gate's value, so that one outlier
cannot trip the monitor but a run of them does. The mean starts at 1 (consistent) and is
judged once ``window`` updates have entered it.

Pure computation: no I/O, no clock.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import chdtri   # chi-square inverse survival function

WINDOW_UPDATES = 50
PROBABILITY = 0.9999


@dataclass
class _Track:
    dof: int
    mean: np.ndarray          # (B,) weighted mean of NIS / dof
    n: np.ndarray             # (B,) updates seen
    bound: float              # the mean's chi-square bound
    excess: np.ndarray        # (B,) NisMonitor.excess, as of the last update (read-only)


class NisMonitor:
    """Windowed NIS per measurement name for B realizations (see the module docstring)."""

    def __init__(self, batch: int, window: int = WINDOW_UPDATES,
                 probability: float = PROBABILITY) -> None:
        self.B = batch
        self.window = window
        self.probability = probability
        self._lam = 1.0 - 1.0 / window
        self._tracks: dict[str, _Track] = {}

    def bound(self, dof: int) -> float:
        """The bound on the weighted mean of NIS / dof for ``dof`` degrees of freedom."""
        nu = dof * (1.0 + self._lam) / (1.0 - self._lam)
        return float(chdtri(nu, 1.0 - self.probability) / nu)

    def observe(self, name: str, nis: np.ndarray, dof: int, considered: np.ndarray,
                gate: float | None) -> None:
        """One update of ``name``: its NIS (B,), for the realizations ``considered``; a NIS
        above the innovation gate ``gate`` (None: no gate) enters at the gate."""
        t = self._tracks.get(name)
        if t is None or t.dof != dof:
            t = self._tracks[name] = _Track(dof, np.ones(self.B), np.zeros(self.B, int),
                                            self.bound(dof), _read_only(np.ones(self.B)))
        r = np.asarray(nis, float)
        if gate is not None and math.isfinite(gate):
            r = np.minimum(r, gate)
        r = np.where(np.isfinite(r), r, t.mean * dof) / dof
        t.mean = np.where(considered, self._lam * t.mean + (1.0 - self._lam) * r, t.mean)
        t.n = t.n + considered
        t.excess = _read_only(np.where((t.n >= self.window) & (t.mean > t.bound), t.mean, 1.0))

    def ratio(self, name: str) -> np.ndarray:
        """Weighted mean NIS / dof of ``name`` over its bound (B,): > 1 inconsistent; NaN
        before ``window`` updates (not judged yet) or for an unknown name."""
        t = self._tracks.get(name)
        if t is None:
            return np.full(self.B, np.nan)
        return np.where(t.n >= self.window, t.mean / t.bound, np.nan)

    def excess(self, name: str) -> np.ndarray:
        """How overconfident ``name``'s updates look (B,): the weighted mean NIS / dof where
        it exceeds its bound, else 1 (consistent, or not judged yet)."""
        t = self._tracks.get(name)
        if t is None:
            return np.ones(self.B)
        return t.excess                    # found at the update: excess() is asked far more

    def inconsistent(self, name: str) -> np.ndarray:
        """Whether ``name`` is judged inconsistent (B,)."""
        return self.excess(name) > 1.0

    @property
    def names(self) -> list[str]:
        """The measurement names seen."""
        return list(self._tracks)


def _read_only(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a
